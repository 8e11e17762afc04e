"""The embedded "VLM": one recorded constraint program per task, written the way a VLM writes them
(ReKep style: `def stageN_{subgoal|path}_constraintM(end_effector, keypoints)` functions, <= 0 when
satisfied), with keypoint indices filled in from the proposed keypoints.

What a VLM has is the annotated image (numbered keypoints on the objects) and the instruction, so
that is all this writer uses: keypoints are chosen by object name and by geometric role (highest,
lowest, top face, left- and right-most in the image, farthest pair), computed from `Keypoints.xyz`
and `Keypoints.uv`, never by fixed index; every position in a program is a keypoint read at run
time (a container's axis is the midpoint of its left- and right-most keypoints, a block's centre
the mean of its top-face keypoints); the only constants are tolerances, offsets and heights in
metres, distances between keypoints and angles, as a VLM would estimate them from the image. No
simulator parameter (object poses, the strike direction, the target, the seat, sizes) is read:
`tests/constraints/test_embedded_honest.py` checks the constants against the world's private ones.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.constraints.base import VlmAnswer
from pipeline.core.context import StageContext
from pipeline.core.types import Keypoints, Observation
from pipeline.sim._script import releases
from pipeline.sim._world import WorldSpec

HELPER = '''def keypoint_distance_change(keypoints, i, j, d0):
    """How far the distance between keypoints i and j has drifted from its initial value d0 (m)."""
    return np.abs(np.linalg.norm(keypoints[i] - keypoints[j]) - d0)
'''

TOP_FACE_M = 0.01  # keypoints within this of an object's highest keypoint are on its top face


def _f(x: float) -> str:
    return f"{float(x):.4f}"


def _nested(fn: str, ids: list[int]) -> str:
    out = f"keypoints[{ids[0]}]"
    for i in ids[1:]:
        out = f"{fn}({out}, keypoints[{i}])"
    return out


def _box_centre(ids: list[int]) -> str:
    """The middle of the keypoints' bounding box: a block's centre whichever of its faces they sit on
    (the mean leans towards the side with more keypoints). Elementwise, so it evaluates batched."""
    if len(ids) == 1:
        return f"keypoints[{ids[0]}]"
    return f"({_nested('np.minimum', ids)} + {_nested('np.maximum', ids)}) / 2.0"


def _mean(ids: list[int]) -> str:
    if len(ids) == 1:
        return f"keypoints[{ids[0]}]"
    return "(" + " + ".join(f"keypoints[{i}]" for i in ids) + f") / {float(len(ids)):.1f}"


class _Picker:
    """Keypoint roles from the keypoints alone (what the VLM reads off the annotated image)."""

    def __init__(self, task: str, kp: Keypoints):
        self.task = task
        self.xyz = np.asarray(kp.xyz, dtype=np.float64)
        self.uv = np.asarray(kp.uv, dtype=np.float64)
        self.names = tuple(kp.object_names)

    def on(self, name: str) -> list[int]:
        ids = [i for i, n in enumerate(self.names) if n == name]
        if not ids:
            raise ValueError(f"recorded_program: no keypoint on {name!r} (task {self.task}); "
                             f"keypoints are on: {', '.join(sorted(set(self.names))) or 'nothing'}")
        return ids

    def highest(self, name: str) -> int:
        ids = self.on(name)
        return ids[int(np.argmax(self.xyz[ids, 2]))]

    def lowest(self, name: str) -> int:
        ids = self.on(name)
        return ids[int(np.argmin(self.xyz[ids, 2]))]

    def top(self, name: str, tol: float = TOP_FACE_M) -> list[int]:
        """The object's keypoints on its top face (within `tol` of its highest one)."""
        ids = self.on(name)
        z = self.xyz[ids, 2]
        return [i for i, zi in zip(ids, z) if zi >= z.max() - tol]

    def sides(self, name: str) -> tuple[int, int]:
        """The object's left- and right-most keypoints in the image (its silhouette's sides)."""
        ids = self.on(name)
        u = self.uv[ids, 0]
        return ids[int(np.argmin(u))], ids[int(np.argmax(u))]

    def centre_kp(self, ids: list[int]) -> int:
        """The keypoint of `ids` nearest their mean in xy."""
        c = self.xyz[ids, :2].mean(axis=0)
        return ids[int(np.argmin(np.linalg.norm(self.xyz[ids, :2] - c, axis=1)))]

    def nearest(self, ids: list[int], i: int) -> int:
        """The keypoint of `ids` nearest keypoint i."""
        return ids[int(np.argmin(np.linalg.norm(self.xyz[ids] - self.xyz[i], axis=1)))]

    def dist(self, i: int, j: int, dims: int = 3) -> float:
        return float(np.linalg.norm(self.xyz[i, :dims] - self.xyz[j, :dims]))

    def pair(self, name: str) -> tuple[int, int, float] | None:
        ids = self.on(name)
        if len(ids) < 2:
            return None
        P = self.xyz[ids]
        D = np.linalg.norm(P[:, None] - P[None], axis=2)
        a, b = np.unravel_index(np.argmax(D), D.shape)
        return ids[a], ids[b], float(D[a, b])

    def width(self, name: str) -> float:
        """The object's width in xy: the largest xy distance between two of its keypoints."""
        ids = self.on(name)
        P = self.xyz[ids, :2]
        return float(np.linalg.norm(P[:, None] - P[None], axis=2).max()) if len(ids) > 1 else 0.0


SETTLED = 0.85  # the last 15% of a rollout is its end state: the second stage, where the goal must hold


def _fn(stage: int, kind: str, k: int, doc: str, body: str) -> str:
    """One ReKep-style constraint function `stage{stage}_{kind}_constraint{k}`."""
    return f'def stage{stage}_{kind}_constraint{k}(end_effector, keypoints):\n    """{doc}"""\n{body}'


def _shape(p: _Picker, name: str, label: str) -> tuple[str, str] | None:
    pr = p.pair(name)
    if pr is None:
        return None
    a, b, d0 = pr
    return (f"The {label} keeps its shape: keypoints {a} and {b} stay {d0 * 100:.1f} cm apart (within 8 mm).",
            f"    return keypoint_distance_change(keypoints, {a}, {b}, {_f(d0)}) - 0.008\n")


def _stands(p: _Picker, name: str, label: str) -> tuple[str, str]:
    t, b = p.highest(name), p.lowest(name)
    dz = float(p.xyz[t, 2] - p.xyz[b, 2])
    return (f"The {label} stands as it is: its top keypoint {t} stays {dz * 100:.1f} cm above its lowest keypoint {b}.",
            f"    return np.abs(keypoints[{t}][2] - keypoints[{b}][2] - {_f(dz)}) - 0.012\n")


def _on_table(p: _Picker, name: str, label: str) -> tuple[str, str]:
    i = p.lowest(name)
    return (f"The {label} stays on the table: its lowest keypoint {i} is never lifted above 1.5 cm.",
            f"    return keypoints[{i}][2] - 0.015\n")


Spec = tuple[str, str] | None  # (docstring, body) of one constraint; None: not written (too few keypoints)


def _still_and_rigid(p: _Picker, still: tuple[str, str], moved: tuple[str, str]) -> list[Spec]:
    """(object, label) `still` stays on the table standing; `moved` keeps its shape and stands as it is."""
    return [_on_table(p, *still), _stands(p, *still), _shape(p, *moved), _stands(p, *moved)]


def _stack(p: _Picker) -> tuple[list[Spec], list[Spec], list[Spec], int]:
    G, R = p.on("green_block"), p.on("red_block")
    GT, RT = p.top("green_block"), p.top("red_block")  # their top faces (the red top's height is where green lands)
    gl = p.lowest("green_block")
    gl0 = float(p.xyz[gl, 2])  # the green block stands on the table (z = 0): this keypoint's height above its bottom
    half = 0.9 * 0.5 * 0.5 * (p.width("red_block") + p.width("green_block")) / np.sqrt(2.0)
    both = [
        _on_table(p, "red_block", "red block"),
        _shape(p, "green_block", "green block"),
        _stands(p, "green_block", "green block"),  # carried upright: a tilt would not sit flat on red
        ("The green block never sinks into the red block (no interpenetration).",
         f"    green = {_box_centre(G)}\n    red = {_box_centre(R)}\n    red_top = {_mean(RT)}\n"
         f"    overlap = {_f(half)} - np.linalg.norm(green[:2] - red[:2])\n"
         f"    below = red_top[2] - (keypoints[{gl}][2] - {_f(gl0)}) - 0.004\n"
         "    return np.where(overlap > 0.0, below, np.minimum(overlap, below))  # over the red block: how deep\n"),
    ]
    goal = [
        ("At rest, the green block is centred over the red block (the middles of their keypoints' boxes within 1 cm).",
         f"    green = {_box_centre(G)}\n    red = {_box_centre(R)}\n    return np.linalg.norm(green[:2] - red[:2]) - 0.01\n"),
        (f"At rest, the green block sits on the red block's top: its low keypoint {gl}, {gl0 * 100:.1f} cm above its "
         "bottom, within 5 mm.",
         f"    red_top = {_mean(RT)}\n    return np.abs(keypoints[{gl}][2] - red_top[2] - {_f(gl0)}) - 0.005\n"),
    ]
    return both, [], goal, p.centre_kp(GT)


def _press(p: _Picker) -> tuple[list[Spec], list[Spec], list[Spec], int]:
    arm, base = p.on("stapler_arm"), p.on("stapler_base")
    f = p.highest("stapler_arm")  # the open arm's front is its highest point
    b = max(arm, key=lambda i: p.dist(i, f))  # its back, at the hinge
    bt = p.highest("stapler_base")
    bb = p.nearest(base, b)
    d_hinge = p.dist(b, bb)
    both = [
        ("The arm's front never goes through the base (never more than 1 cm below the flat arm's height).",
         f"    return keypoints[{bt}][2] + 0.02 - keypoints[{f}][2] - 0.01\n"),
        (f"The arm stays on its hinge: its back keypoint {b} stays {d_hinge * 100:.1f} cm from the base's keypoint {bb}.",
         f"    return keypoint_distance_change(keypoints, {b}, {bb}, {_f(d_hinge)}) - 0.012\n"),
        _on_table(p, "stapler_base", "stapler base"),
        _shape(p, "stapler_arm", "stapler arm"),
    ]
    goal = [
        (f"At rest, the stapler arm is pressed flat: the line from its back keypoint {b} to its front keypoint {f} "
         "within 7 degrees of level (radians).",
         f"    v = keypoints[{f}] - keypoints[{b}]\n"
         "    return np.abs(np.arcsin(np.clip(v[2] / (np.linalg.norm(v) + 1e-9), -1.0, 1.0))) - np.radians(7.0)\n"),
    ]
    return both, [], goal, f


def _hammer(p: _Picker) -> tuple[list[Spec], list[Spec], list[Spec], int]:
    hammer = p.on("hammer")
    B = p.top("block")
    face = min(hammer, key=lambda i: p.dist(i, p.centre_kp(B), 2))  # the hammer's face, towards the block
    near = p.nearest(p.on("block"), face)  # the block's side that faces the hammer
    end = max(hammer, key=lambda i: p.dist(i, face))  # the handle's end, farthest from the face
    mid = 0.5 * (p.xyz[face] + p.xyz[end])
    handle = min(hammer, key=lambda i: float(np.linalg.norm(p.xyz[i] - mid)))  # held halfway along
    both = [
        (f"The hammer's face never goes into the block: at most 1 cm past the block's near side (keypoint {near}).",
         f"    block = {_mean(B)}\n    into = block[:2] - keypoints[{near}][:2]\n"
         f"    return np.dot(keypoints[{face}][:2] - keypoints[{near}][:2], into) / (np.linalg.norm(into) + 1e-9) - 0.01\n"),
        _on_table(p, "block", "block"),
        _shape(p, "hammer", "hammer"),
        _shape(p, "block", "block"),
    ]
    goal = [
        (f"At rest, the hammer's face (keypoint {face}) is against the block it knocked: within 3 cm of the block's "
         "top centre.",
         f"    block = {_mean(B)}\n    return np.linalg.norm(keypoints[{face}][:2] - block[:2]) - 0.03\n"),
    ]
    return both, [], goal, handle


def _place(p: _Picker) -> tuple[list[Spec], list[Spec], list[Spec], int]:
    B, T = p.top("block"), p.on("target")
    bl = p.lowest("block")
    dz = float(p.xyz[bl, 2])  # the block stands on the table (z = 0): this keypoint's height above its bottom
    s1, s2 = p.sides("bottle")
    bt = p.highest("bottle")
    r_bottle = 0.5 * p.dist(s1, s2, 2)
    r_clear = r_bottle + 0.5 * p.width("block") + 0.015
    both = _still_and_rigid(p, ("bottle", "water bottle"), ("block", "block"))
    moving = [
        (f"The block keeps clear of the water bottle: at least {r_clear * 100:.1f} cm from its axis unless above its top.",
         f"    block = {_mean(B)}\n    axis = (keypoints[{s1}] + keypoints[{s2}]) / 2.0\n"
         f"    d = np.linalg.norm(block[:2] - axis[:2])\n"
         f"    near = {_f(r_clear)} - d\n    touching = {_f(r_bottle + 0.5 * p.width('block'))} - d\n"
         f"    below = keypoints[{bt}][2] + 0.01 - keypoints[{bl}][2]\n"
         "    return np.where(touching > 0.0, below, np.minimum(near, below))  # through the bottle: how deep\n"),
    ]
    goal = [
        ("At rest, the block is on the red target: its top's centre within 6 mm of the target's centre.",
         f"    block = {_mean(B)}\n    target = {_mean(T)}\n    return np.linalg.norm(block[:2] - target[:2]) - 0.006\n"),
        (f"At rest, the block stands on the table: its lowest keypoint {bl} back at {dz * 100:.1f} cm above the "
         "table, within 5 mm.",
         f"    return np.abs(keypoints[{bl}][2] - {_f(dz)}) - 0.005\n"),
    ]
    return both, moving, goal, p.centre_kp(B)


def _open_lid(p: _Picker) -> tuple[list[Spec], list[Spec], list[Spec], int]:
    L = p.top("lid")
    ll = p.lowest("lid")
    c1, c2 = p.sides("container")
    cb, ct = p.lowest("container"), p.highest("container")
    r = 0.5 * p.dist(c1, c2, 2)
    rest = float(p.xyz[ll, 2] - p.xyz[ct, 2])  # the lid's bottom above the container's top keypoint
    both = _still_and_rigid(p, ("container", "container"), ("lid", "lid"))
    moving = [
        (f"The lid never goes down into the container: while over it, its bottom never 4 mm below where it rests, "
         f"{rest * 100:.1f} cm above keypoint {ct}.",
         f"    lid = {_mean(L)}\n    axis = (keypoints[{c1}] + keypoints[{c2}]) / 2.0\n"
         f"    over = {_f(r + 0.5 * p.width('lid'))} - np.linalg.norm(lid[:2] - axis[:2])\n"
         f"    below = keypoints[{ct}][2] + {_f(rest)} - keypoints[{ll}][2] - 0.004\n"
         "    return np.where(over > 0.0, below, np.minimum(over, below))  # over the container: how deep\n"),
    ]
    goal = [
        ("At rest, the lid is off and beside the container: 7 to 19 cm from its axis.",
         f"    lid = {_mean(L)}\n    axis = (keypoints[{c1}] + keypoints[{c2}]) / 2.0\n"
         "    d = np.linalg.norm(lid[:2] - axis[:2])\n    return np.maximum(0.07 - d, d - 0.19)\n"),
        (f"At rest, the lid lies on the table: its lowest keypoint {ll} within 5 mm of the container's lowest {cb}.",
         f"    return np.abs(keypoints[{ll}][2] - keypoints[{cb}][2]) - 0.005\n"),
    ]
    return both, moving, goal, p.highest("lid")


def _pour(p: _Picker) -> tuple[list[Spec], list[Spec], list[Spec], int]:
    cup = p.on("cup")
    t = p.highest("cup")
    M = p.top("cup")  # the rim: the cup stands upright, so its highest keypoints ring its mouth
    close = [i for i in cup if i != t and p.dist(i, t, 2) < 0.02]
    b = min(close or [i for i in cup if i != t] or [t], key=lambda i: p.xyz[i, 2])
    s1, s2 = p.sides("bowl")
    bt = p.highest("bowl")
    r_in = 0.5 * p.dist(s1, s2, 2) - 0.015
    both = [
        _on_table(p, "bowl", "bowl"),
        _shape(p, "cup", "cup"),
        _stands(p, "bowl", "bowl"),
    ]
    goal = [
        (f"At the end, the cup is tipped over: its side (keypoints {b} to {t}) turned at least 60 degrees from upright.",
         f"    v = keypoints[{t}] - keypoints[{b}]\n    return v[2] / (np.linalg.norm(v) + 1e-9) - np.cos(np.radians(60.0))\n"),
        ("At the end, the cup's mouth (the middle of its rim keypoints) is over the bowl, inside its rim.",
         f"    mouth = {_mean(M)}\n    bowl = (keypoints[{s1}] + keypoints[{s2}]) / 2.0\n"
         f"    return np.linalg.norm(mouth[:2] - bowl[:2]) - {_f(r_in)}\n"),
        (f"At the end, the cup pours from above: its mouth at least 2 cm above the bowl's rim (keypoint {bt}), not "
         "dipped into the bowl.",
         f"    mouth = {_mean(M)}\n    return keypoints[{bt}][2] + 0.02 - mouth[2]\n"),
    ]
    return both, [], goal, t


def _functions(both: list[Spec], moving: list[Spec], goal: list[Spec]) -> list[str]:
    """Stage 1 (the motion): `both` and `moving` as path constraints. Stage 2 (the end state, the last
    1 - SETTLED of the rollout): `both` again and the goal, all as path constraints, so that the goal must
    hold at every step of the end state (a goal met at one step only is a pass-through, not a result)."""
    out, k = [], 0
    for doc, body in [c for c in both + moving if c]:
        k += 1
        out.append(_fn(1, "path", k, doc, body))
    k = 0
    for doc, body in [c for c in goal + both if c]:
        k += 1
        out.append(_fn(2, "path", k, doc, body))
    return out


_TASKS = {"stack": _stack, "press": _press, "hammer": _hammer, "place-securely": _place,
          "open-lid": _open_lid, "pour": _pour}


def recorded_program(world: WorldSpec, keypoints: Keypoints) -> tuple[str, dict[str, Any]]:
    """The embedded VLM's constraint program for `world`'s task over `keypoints`.

    Only the task and the instruction are read from `world`; everything else comes from the
    keypoints (what the VLM sees).

    Returns:
        (program source: `def stage1_{subgoal|path}_constraintN(end_effector, keypoints)` functions
        and one helper, metadata: grasp_keypoint, grasp_keypoints, release_keypoints, num_stages,
        init_keypoint_positions).
    """
    if keypoints.count == 0:
        raise ValueError("recorded_program: no keypoints; propose keypoints on the observation first")
    task = world.task
    both, moving, goal, grasp = _TASKS[task](_Picker(task, keypoints))
    funcs = _functions(both, moving, goal)
    header = (f"# Task: {world.instruction}.\n"
              f"# Stage 1 is the motion, stage 2 the end state (the last {round((1 - SETTLED) * 100)}% of the video):\n"
              "# path constraints hold at every step of their stage, so the goal must hold throughout\n"
              "# the end state. Costs are in metres (angles in radians); <= 0 means satisfied.\n")
    # The stages' timing travels in the source too (module constants of the metadata's names), so a
    # program saved as a .py file and imported elsewhere keeps its end state at the last 15%.
    timing = f"num_stages = 2\nstage_bounds = [0.0, {SETTLED}, 1.0]\n"
    source = header + "\n" + timing + "\n" + HELPER + "\n\n" + "\n\n".join(funcs)
    meta = {
        "grasp_keypoint": int(grasp),
        # held through the motion; a placed object is let go at the end of it
        "grasp_keypoints": [int(grasp), -1 if releases(task) else int(grasp)],
        "release_keypoints": [int(grasp) if releases(task) else -1, -1],
        "num_stages": 2,
        "stage_bounds": [0.0, SETTLED, 1.0],
        "init_keypoint_positions": np.asarray(keypoints.xyz, dtype=np.float64).tolist(),
    }
    return source, meta


class RecordedProgramWriter:
    """The embedded `ConstraintWriter`: the recorded program of the tabletop world's task.

    It reads only the task and the instruction from the world spec (what a VLM is told) and
    writes the program over the keypoints (what a VLM sees marked on the image).
    """

    name = "embedded:recorded-program"

    def __init__(self, world: WorldSpec) -> None:
        self.world = world

    def write(self, observation: Observation, keypoints: Keypoints, ctx: StageContext | None = None) -> VlmAnswer:
        """The program over `keypoints`, with its ReKep metadata (`recorded_program`)."""
        source, meta = recorded_program(self.world, keypoints)
        return VlmAnswer(source=source, metadata=meta)
