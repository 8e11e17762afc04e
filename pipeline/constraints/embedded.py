"""The embedded "VLM": one recorded constraint program per task, written the way a VLM writes them
(ReKep style: `def stageN_{subgoal|path}_constraintM(end_effector, keypoints)` functions, <= 0 when
satisfied), with keypoint indices filled in from the proposed keypoints.

Keypoints are chosen by object name and by geometric role (nearest the object's top centre,
highest, farthest pair, ...), computed from `Keypoints.xyz`, never by fixed index; the numbers in
the program (offsets, heights, the strike direction) are what a VLM would estimate from the image,
here read from the world spec.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.constraints.base import VlmAnswer
from pipeline.core.context import StageContext
from pipeline.core.types import Keypoints, Observation
from pipeline.sim import _geometry as geo
from pipeline.sim._script import releases
from pipeline.sim._world import WorldSpec, arm_pose

HELPER = '''def keypoint_distance_change(keypoints, i, j, d0):
    """How far the distance between keypoints i and j has drifted from its initial value d0 (m)."""
    return np.abs(np.linalg.norm(keypoints[i] - keypoints[j]) - d0)
'''


def _v(x) -> str:
    x = np.atleast_1d(np.asarray(x, dtype=np.float64))
    return "np.array([" + ", ".join(f"{float(a):.4f}" for a in x) + "])"


def _f(x: float) -> str:
    return f"{float(x):.4f}"


def _mean(ids: list[int]) -> str:
    if len(ids) == 1:
        return f"keypoints[{ids[0]}]"
    return "(" + " + ".join(f"keypoints[{i}]" for i in ids) + f") / {float(len(ids)):.1f}"


class _Picker:
    def __init__(self, world: WorldSpec, kp: Keypoints):
        self.world = world
        self.xyz = np.asarray(kp.xyz, dtype=np.float64)
        self.names = tuple(kp.object_names)

    def on(self, name: str) -> list[int]:
        ids = [i for i, n in enumerate(self.names) if n == name]
        if not ids:
            raise ValueError(f"recorded_program: no keypoint on {name!r} (task {self.world.task}); "
                             f"keypoints are on: {', '.join(sorted(set(self.names))) or 'nothing'}")
        return ids

    def near(self, name: str, point, k: int = 4) -> list[int]:
        ids = self.on(name)
        d = np.linalg.norm(self.xyz[ids] - np.asarray(point), axis=1)
        return [ids[j] for j in np.argsort(d, kind="stable")[:k]]

    def highest(self, name: str) -> int:
        ids = self.on(name)
        return ids[int(np.argmax(self.xyz[ids, 2]))]

    def pair(self, name: str) -> tuple[int, int, float] | None:
        ids = self.on(name)
        if len(ids) < 2:
            return None
        P = self.xyz[ids]
        D = np.linalg.norm(P[:, None] - P[None], axis=2)
        a, b = np.unravel_index(np.argmax(D), D.shape)
        return ids[a], ids[b], float(D[a, b])

    def mean(self, ids: list[int]) -> np.ndarray:
        return self.xyz[ids].mean(axis=0)

    def top_centre(self, name: str) -> np.ndarray:
        o = self.world.obj(name)
        return geo.apply(o.pose, np.array([[0.0, 0.0, o.height()]]))[0]


def _shape(p: _Picker, name: str, label: str, k: int) -> str:
    pr = p.pair(name)
    if pr is None:
        return ""
    a, b, d0 = pr
    return f'''def stage1_path_constraint{k}(end_effector, keypoints):
    """The {label} keeps its shape: keypoints {a} and {b} stay {d0 * 100:.1f} cm apart."""
    return keypoint_distance_change(keypoints, {a}, {b}, {_f(d0)}) - 0.012
'''


def _stays(p: _Picker, name: str, label: str, k: int, tol: float) -> str:
    i = p.highest(name)
    return f'''def stage1_path_constraint{k}(end_effector, keypoints):
    """The {label} stays where it is (its top keypoint {i} moves less than {tol * 100:.1f} cm)."""
    return np.linalg.norm(keypoints[{i}] - {_v(p.xyz[i])}) - {_f(tol)}
'''


def _stack(w: WorldSpec, p: _Picker) -> tuple[list[str], int]:
    G = p.near("green_block", p.top_centre("green_block"))
    R = p.near("red_block", p.top_centre("red_block"))
    g0, r0 = p.mean(G), p.mean(R)
    c = (g0 - w.obj("green_block").pose[:3, 3]) - (r0 - w.obj("red_block").pose[:3, 3])
    h_red = w.obj("red_block").height()
    off_z = g0[2] + h_red - r0[2]
    half = 0.9 * 0.5 * (w.obj("red_block").parts[0].size[0] + w.obj("green_block").parts[0].size[0])
    fs = [
        f'''def stage1_subgoal_constraint1(end_effector, keypoints):
    """The green block is centred over the red block (within 1.5 cm)."""
    green = {_mean(G)}
    red = {_mean(R)}
    return np.linalg.norm(green[:2] - red[:2] - {_v(c[:2])}) - 0.015
''',
        f'''def stage1_subgoal_constraint2(end_effector, keypoints):
    """The green block's bottom rests on the red block's top (within 1 cm)."""
    green = {_mean(G)}
    red = {_mean(R)}
    return np.abs(green[2] - red[2] - {_f(off_z)}) - 0.01
''',
        _stays(p, "red_block", "red block", 1, 0.02),
        _shape(p, "green_block", "green block", 2),
        f'''def stage1_path_constraint3(end_effector, keypoints):
    """The green block never sinks into the red block (no interpenetration)."""
    green = {_mean(G)}
    red = {_mean(R)}
    overlap = {_f(half)} - np.linalg.norm(green[:2] - red[:2] - {_v(c[:2])})
    below = (red[2] + {_f(h_red - r0[2])}) - (green[2] - {_f(g0[2])}) - 0.008
    return np.minimum(overlap, below)
''',
    ]
    return fs, p.near("green_block", p.top_centre("green_block"), 1)[0]


def _press(w: WorldSpec, p: _Picker) -> tuple[list[str], int]:
    Tb = w.obj("stapler_base").pose
    hinge = w.params["hinge_base"]
    T_arm0 = w.obj("stapler_arm").pose
    H = geo.apply(Tb, np.array([hinge]))[0]
    arm = p.on("stapler_arm")
    along = [float((geo.inv_pose(T_arm0)[:3, :3] @ p.xyz[i] + geo.inv_pose(T_arm0)[:3, 3])[0]) for i in arm]
    f = arm[int(np.argmax(along))]
    b = arm[int(np.argmin(along))]
    closed = geo.apply(arm_pose(Tb, hinge, 0.0) @ geo.inv_pose(T_arm0), p.xyz[f][None])[0]
    db = float(np.linalg.norm(p.xyz[b] - H))
    fs = [
        f'''def stage1_subgoal_constraint1(end_effector, keypoints):
    """The stapler arm is pressed down: its front keypoint {f} reaches the closed height (within 6 mm)."""
    return np.abs(keypoints[{f}][2] - {_f(closed[2])}) - 0.006
''',
        f'''def stage1_path_constraint1(end_effector, keypoints):
    """The arm's front never goes through the base (at most 8 mm below the closed height)."""
    return {_f(closed[2])} - keypoints[{f}][2] - 0.008
''',
        f'''def stage1_path_constraint2(end_effector, keypoints):
    """The arm stays on its hinge: keypoint {b} keeps its distance to the hinge at the back."""
    return np.abs(np.linalg.norm(keypoints[{b}] - {_v(H)}) - {_f(db)}) - 0.012
''',
        _stays(p, "stapler_base", "stapler base", 3, 0.012),
        _shape(p, "stapler_arm", "stapler arm", 4),
    ]
    return fs, f


def _hammer(w: WorldSpec, p: _Picker) -> tuple[list[str], int]:
    Th = w.obj("hammer").pose
    head_c = geo.apply(Th, np.array([np.array(w.params["head_local"]) + [0, 0, 0.016]]))[0]
    Hd = p.near("hammer", head_c, 3)
    B = p.near("block", p.top_centre("block"))
    b0, h0 = p.mean(B), p.mean(Hd)
    d = np.array(w.params["strike_dir"])
    perp = np.array([-d[1], d[0], 0.0])
    bt = p.highest("block")
    fs = [
        f'''def stage1_subgoal_constraint1(end_effector, keypoints):
    """The block is knocked at least 3 cm along the strike direction."""
    block = {_mean(B)}
    return 0.03 - np.dot(block - {_v(b0)}, {_v(d)})
''',
        f'''def stage1_path_constraint1(end_effector, keypoints):
    """The block stays on the table (its top keypoint {bt} keeps its height within 1.2 cm)."""
    return np.abs(keypoints[{bt}][2] - {_f(p.xyz[bt][2])}) - 0.012
''',
        f'''def stage1_path_constraint2(end_effector, keypoints):
    """The block is not pushed sideways to the strike (less than 2 cm)."""
    block = {_mean(B)}
    return np.abs(np.dot(block - {_v(b0)}, {_v(perp)})) - 0.02
''',
        _shape(p, "hammer", "hammer", 3),
        f'''def stage1_subgoal_constraint2(end_effector, keypoints):
    """The hammer head ends low, at the block's height (within 1.5 cm)."""
    head = {_mean(Hd)}
    return np.abs(head[2] - {_f(h0[2] + 0.006)}) - 0.015
''',
    ]
    handle = geo.apply(Th, np.array([[0.0, 0.0, 0.022]]))[0]
    return fs, p.near("hammer", handle, 1)[0]


def _place(w: WorldSpec, p: _Picker) -> tuple[list[str], int]:
    B = p.near("block", p.top_centre("block"))
    b0 = p.mean(B)
    c = b0 - w.obj("block").pose[:3, 3]
    target = np.array(w.params["target_xy"]) + c[:2]
    axis = w.obj("bottle").pose[:2, 3] + c[:2]
    r_clear = w.params["bottle_radius"] + 0.5 * np.sqrt(2) * w.obj("block").parts[0].size[0] + 0.015
    fs = [
        f'''def stage1_subgoal_constraint1(end_effector, keypoints):
    """The block is on the red target (within 2 cm)."""
    block = {_mean(B)}
    return np.linalg.norm(block[:2] - {_v(target)}) - 0.02
''',
        f'''def stage1_subgoal_constraint2(end_effector, keypoints):
    """The block rests on the table at the end (back at its initial height within 1 cm)."""
    block = {_mean(B)}
    return np.abs(block[2] - {_f(b0[2])}) - 0.01
''',
        _stays(p, "bottle", "water bottle", 1, 0.015),
        f'''def stage1_path_constraint2(end_effector, keypoints):
    """The block keeps clear of the water bottle: at least {r_clear * 100:.1f} cm from its axis unless above its top."""
    block = {_mean(B)}
    near = {_f(r_clear)} - np.linalg.norm(block[:2] - {_v(axis)})
    below = {_f(w.params["bottle_height"] + 0.01)} - (block[2] - {_f(b0[2])})
    return np.minimum(near, below)
''',
        _shape(p, "block", "block", 3),
    ]
    return fs, p.near("block", p.top_centre("block"), 1)[0]


def _open_lid(w: WorldSpec, p: _Picker) -> tuple[list[str], int]:
    seat = np.array(w.params["seat"])
    L = p.near("lid", p.top_centre("lid"))
    l0 = p.mean(L)
    c = l0 - seat
    axis = seat[:2] + c[:2]
    r = w.params["container_radius"]
    fs = [
        f'''def stage1_subgoal_constraint1(end_effector, keypoints):
    """The lid is put down next to the container: 7 to 19 cm from its axis."""
    lid = {_mean(L)}
    d = np.linalg.norm(lid[:2] - {_v(axis)})
    return np.maximum(0.07 - d, d - 0.19)
''',
        f'''def stage1_subgoal_constraint2(end_effector, keypoints):
    """The lid lies on the table at the end (its bottom within 1.2 cm of the table)."""
    lid = {_mean(L)}
    return np.abs(lid[2] - {_f(c[2])}) - 0.012
''',
        _stays(p, "container", "container", 1, 0.015),
        f'''def stage1_path_constraint2(end_effector, keypoints):
    """The lid never goes down into the container (no interpenetration)."""
    lid = {_mean(L)}
    inside = {_f(r + 0.005)} - np.linalg.norm(lid[:2] - {_v(axis)})
    below = {_f(seat[2] - 0.008)} - (lid[2] - {_f(c[2])})
    return np.minimum(inside, below)
''',
        _shape(p, "lid", "lid", 3),
    ]
    return fs, p.near("lid", p.top_centre("lid"), 1)[0]


def _pour(w: WorldSpec, p: _Picker) -> tuple[list[str], int]:
    cup = p.on("cup")
    t = p.highest("cup")
    close = [i for i in cup if i != t and np.linalg.norm(p.xyz[i, :2] - p.xyz[t, :2]) < 0.02]
    b = min(close or [i for i in cup if i != t] or [t], key=lambda i: p.xyz[i, 2])
    v0 = p.xyz[t] - p.xyz[b]
    bowl = w.obj("bowl").pose[:3, 3]
    rb, hb = w.params["bowl_radius"], w.params["bowl_height"]
    fs = [
        f'''def stage1_subgoal_constraint1(end_effector, keypoints):
    """The cup is tipped over: its side (keypoints {b} to {t}) turned at least 60 degrees."""
    v = keypoints[{t}] - keypoints[{b}]
    v0 = {_v(v0)}
    return np.dot(v, v0) / (np.linalg.norm(v) * np.linalg.norm(v0) + 1e-9) - 0.5
''',
        f'''def stage1_subgoal_constraint2(end_effector, keypoints):
    """The cup's rim (keypoint {t}) is over the bowl, inside its rim."""
    return np.linalg.norm(keypoints[{t}][:2] - {_v(bowl[:2])}) - {_f(rb - 0.01)}
''',
        f'''def stage1_subgoal_constraint3(end_effector, keypoints):
    """The cup's rim stays above the bowl's rim (the cup does not dip into the bowl)."""
    return {_f(hb + 0.005)} - keypoints[{t}][2]
''',
        _stays(p, "bowl", "bowl", 1, 0.015),
        _shape(p, "cup", "cup", 2),
    ]
    return fs, t


_TASKS = {"stack": _stack, "press": _press, "hammer": _hammer, "place-securely": _place,
          "open-lid": _open_lid, "pour": _pour}


def recorded_program(world: WorldSpec, keypoints: Keypoints) -> tuple[str, dict[str, Any]]:
    """The embedded VLM's constraint program for `world`'s task over `keypoints`.

    Returns:
        (program source: `def stage1_{subgoal|path}_constraintN(end_effector, keypoints)` functions
        and one helper, metadata: grasp_keypoint, grasp_keypoints, release_keypoints, num_stages,
        init_keypoint_positions).
    """
    if keypoints.count == 0:
        raise ValueError("recorded_program: no keypoints; propose keypoints on the observation first")
    p = _Picker(world, keypoints)
    funcs, grasp = _TASKS[world.task](world, p)
    funcs = [f for f in funcs if f]
    header = (f"# Task: {world.instruction}.\n"
              "# One stage spanning the whole motion: sub-goal constraints hold at the end, path\n"
              "# constraints at every step. Costs are in metres; <= 0 means satisfied.\n")
    source = header + "\n" + HELPER + "\n\n" + "\n\n".join(funcs)
    meta = {
        "grasp_keypoint": int(grasp),
        "grasp_keypoints": [int(grasp)],
        "release_keypoints": [int(grasp) if releases(world.task) else -1],
        "num_stages": 1,
        "init_keypoint_positions": np.asarray(keypoints.xyz, dtype=np.float64).tolist(),
    }
    return source, meta


class RecordedProgramWriter:
    """The embedded `ConstraintWriter`: the recorded program of the tabletop world's task.

    It reads the task and the numbers a VLM would estimate from the image from the world spec; the
    observation is not looked at.
    """

    name = "embedded:recorded-program"

    def __init__(self, world: WorldSpec) -> None:
        self.world = world

    def write(self, observation: Observation, keypoints: Keypoints, ctx: StageContext | None = None) -> VlmAnswer:
        """The program over `keypoints`, with its ReKep metadata (`recorded_program`)."""
        source, meta = recorded_program(self.world, keypoints)
        return VlmAnswer(source=source, metadata=meta)
