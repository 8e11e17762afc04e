"""The embedded VLM is honest: no constant in a recorded program is a hidden simulator parameter.

A VLM sees the annotated image (numbered keypoints) and the instruction. Its program may hold
tolerances, offsets and heights in metres, distances between keypoints and keypoint indices, but no
value it could only have read from the simulator. This walks each program's AST and compares its
constants, kind against kind, with the world's private parameters (`WorldSpec`: object poses,
sizes, `params`):

- positions: every 3-vector built from literals (`np.array([x, y, z])`) against every private 3D
  point (each object's origin and top centre, the lid's seat, the stapler's hinge, the hammer
  head's centre, the cup's mouth, the target, the bottle's top), and every 2-vector against their
  xy; within 5 mm fails;
- coordinates: a scalar literal added to or subtracted from (or compared with) one coordinate of a
  point (`p[2] - 0.023`, `keypoints[4][0] + 0.1`) is that coordinate: z against the private
  heights above the table (the table plane z = 0 is not hidden and is left out), x and y against
  the private x and y; within 5 mm fails;
- directions: every 2- or 3-vector against the private directions (the strike direction); within
  2 degrees fails;
- angles: a literal given to `np.radians` / `np.deg2rad` (degrees) or to `np.cos` / `np.sin` /
  `np.tan` (radians) against the private angles (the stapler's opening, every object's yaw, the
  strike heading); within 2 degrees fails.

Other scalars (tolerances, keypoint-to-keypoint distances, cosine thresholds) are not positions and
are not compared: a tolerance of 2 cm is of the size of the objects by nature.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, field

import numpy as np
import pytest

from pipeline.constraints.embedded import recorded_program
from pipeline.keypoints import propose_keypoints
from pipeline.sim import TASKS, make_world, observe
from pipeline.sim import _geometry as geo
from pipeline.sim._world import WorldSpec, arm_pose

SEEDS = (0, 1, 2, 3, 100, 101)
POS_TOL_M = 0.005
ANGLE_TOL_DEG = 2.0
ANGLE_FUNCS_DEG = {"radians", "deg2rad"}
ANGLE_FUNCS_RAD = {"cos", "sin", "tan"}


@dataclass
class Private:
    """The world's hidden values, by kind."""

    points: list[np.ndarray] = field(default_factory=list)  # (3,) world points
    directions: list[np.ndarray] = field(default_factory=list)  # (3,) unit vectors
    angles_deg: list[float] = field(default_factory=list)

    def coords(self, axis: int) -> np.ndarray:
        v = np.array([p[axis] for p in self.points])
        return v[np.abs(v) > 1e-9] if axis == 2 else v  # z = 0 is the (visible) table plane


def private_values(w: WorldSpec) -> Private:
    """Every position, direction and angle of the world spec and its task parameters."""
    pv = Private()
    for o in w.objects:
        T = o.pose
        pv.points += [T[:3, 3].copy(), geo.apply(T, np.array([[0.0, 0.0, o.height()]]))[0]]
        pv.angles_deg.append(float(np.degrees(np.arctan2(T[1, 0], T[0, 0]))))
    prm = w.params
    if w.task == "press":
        Tb = w.obj("stapler_base").pose
        pv.points.append(geo.apply(Tb, np.array([prm["hinge_base"]]))[0])
        closed = arm_pose(Tb, prm["hinge_base"], 0.0)
        pv.points.append(geo.apply(closed, np.array([[prm["arm_length"], 0.0, prm["arm_height"]]]))[0])
        pv.angles_deg.append(prm["arm_open_deg"])
    if w.task == "hammer":
        pv.points.append(geo.apply(w.obj("hammer").pose, np.array([prm["head_local"]]))[0])
        d = np.array(prm["strike_dir"], dtype=np.float64)
        pv.directions.append(d / np.linalg.norm(d))
        pv.angles_deg.append(float(np.degrees(np.arctan2(d[1], d[0]))))
    if w.task == "place-securely":
        pv.points.append(np.array([*prm["target_xy"], 0.0]))
        pv.points.append(np.array([*w.obj("bottle").pose[:2, 3], prm["bottle_height"]]))
    if w.task == "open-lid":
        pv.points.append(np.array(prm["seat"], dtype=np.float64))
    if w.task == "pour":
        pv.points.append(geo.apply(w.obj("cup").pose, np.array([prm["mouth_local"]]))[0])
        pv.points.append(np.array([*w.obj("bowl").pose[:2, 3], prm["bowl_height"]]))
    return pv


def _num(node: ast.AST) -> float | None:
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _num(node.operand)
        return None if v is None else (-v if isinstance(node.op, ast.USub) else v)
    return None


def _axis(node: ast.AST) -> int | None:
    """The coordinate `p[k]` (k in 0..2) that `node` reads, if it is one."""
    if isinstance(node, ast.Subscript):
        k = _num(node.slice)
        if k is not None and k in (0.0, 1.0, 2.0):
            return int(k)
    return None


def _func_name(call: ast.Call) -> str:
    f = call.func
    return f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""


@dataclass
class Constants:
    """A program's constants, by kind."""

    vectors: list[np.ndarray] = field(default_factory=list)
    coords: list[tuple[int, float]] = field(default_factory=list)  # (axis, value)
    angles_deg: list[float] = field(default_factory=list)
    scalars: list[float] = field(default_factory=list)  # every numeric literal


def program_constants(source: str) -> Constants:
    """Walk the program's AST and sort its literals into vectors, coordinates and angles."""
    c = Constants()
    for node in ast.walk(ast.parse(source)):
        v = _num(node)
        if v is not None and isinstance(node, ast.Constant):
            c.scalars.append(v)
        if isinstance(node, ast.Call):
            name = _func_name(node)
            if name in ("array", "asarray") and node.args and isinstance(node.args[0], (ast.List, ast.Tuple)):
                vals = [_num(e) for e in node.args[0].elts]
                if len(vals) in (2, 3) and all(x is not None for x in vals):
                    c.vectors.append(np.array(vals, dtype=np.float64))
            for a in node.args:
                x = _num(a)
                if x is not None and name in ANGLE_FUNCS_DEG:
                    c.angles_deg.append(x)
                if x is not None and name in ANGLE_FUNCS_RAD:
                    c.angles_deg.append(float(np.degrees(x)))
        pairs = []
        if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Add, ast.Sub)):
            pairs = [(node.left, node.right), (node.right, node.left)]
        if isinstance(node, ast.Compare) and len(node.comparators) == 1:
            pairs = [(node.left, node.comparators[0]), (node.comparators[0], node.left)]
        for lit, other in pairs:
            x, k = _num(lit), _axis(other)
            if x is not None and k is not None:
                c.coords.append((k, x))
    return c


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = abs(float(a @ b)) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12)  # a line either way round
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def leaks(source: str, w: WorldSpec) -> list[str]:
    """Every constant of `source` within 5 mm / 2 degrees of a private value of `w`, in words."""
    pv, c = private_values(w), program_constants(source)
    out = []
    for v in c.vectors:
        for p in pv.points:
            if np.linalg.norm(v - p[: len(v)]) <= POS_TOL_M:
                out.append(f"position {v.tolist()} is {np.linalg.norm(v - p[:len(v)]) * 1000:.1f} mm from {p[:len(v)].round(4).tolist()}")
        for d in pv.directions:
            if np.linalg.norm(v[:2]) > 1e-9 and _angle_deg(v[:2], d[:2]) <= ANGLE_TOL_DEG:
                out.append(f"direction {v.tolist()} is within {ANGLE_TOL_DEG} deg of {d.round(4).tolist()}")
    for k, x in c.coords:
        near = pv.coords(k)
        if near.size and np.min(np.abs(near - x)) <= POS_TOL_M:
            out.append(f"coordinate {'xyz'[k]} = {x} is within 5 mm of the private {near[np.argmin(np.abs(near - x))]:.4f}")
    for a in c.angles_deg:
        for b in pv.angles_deg:
            if abs((a - b + 180.0) % 360.0 - 180.0) <= ANGLE_TOL_DEG:
                out.append(f"angle {a:.2f} deg is within {ANGLE_TOL_DEG} deg of the private {b:.2f} deg")
    return out


@pytest.mark.parametrize("task", TASKS)
def test_no_program_constant_is_a_private_parameter(task):
    for seed in SEEDS:
        w = make_world(task, seed)
        src, _ = recorded_program(w, propose_keypoints(observe(w)))
        c = program_constants(src)
        assert c.scalars, "the walk found no literal at all"
        assert not leaks(src, w), (task, seed, leaks(src, w))


@pytest.mark.parametrize("task", TASKS)
def test_a_leaked_parameter_is_caught(task):
    """The check is not vacuous: the kind of constant the old programs held is flagged."""
    w = make_world(task, 0)
    pv = private_values(w)
    p = pv.points[-1]
    leaked = [
        f"def f(end_effector, keypoints):\n    return np.linalg.norm(keypoints[0] - np.array([{p[0] + 0.002}, {p[1]}, {p[2]}]))\n",
        f"def f(end_effector, keypoints):\n    return np.linalg.norm(keypoints[0][:2] - np.array([{p[0]}, {p[1] - 0.003}]))\n",
        f"def f(end_effector, keypoints):\n    return np.abs(keypoints[3][0] - {p[0] + 0.004:.4f}) - 0.01\n",
        f"def f(end_effector, keypoints):\n    return np.cos(np.radians({pv.angles_deg[0] + 1.5:.3f})) - keypoints[0][2]\n",
    ]
    for src in leaked:
        assert leaks(src, w), src
    honest = "def f(end_effector, keypoints):\n    return np.abs(keypoints[3][2] - keypoints[1][2] - 0.02) - 0.01\n"
    assert not leaks(honest, w)


def test_the_strike_direction_is_caught():
    w = make_world("hammer", 0)
    d = np.array(w.params["strike_dir"])
    src = (f"def f(end_effector, keypoints):\n    return 0.03 - np.dot(keypoints[2] - keypoints[1], "
           f"np.array([{d[0] * 0.5:.4f}, {d[1] * 0.5:.4f}, 0.0]))\n")
    assert any("direction" in m for m in leaks(src, w))


def test_the_target_has_its_own_keypoints():
    """place-securely's red mark is an instance of its own; every other task keeps its ids."""
    for task in TASKS:
        w = make_world(task, 0)
        obs = observe(w)
        ids = {o.instance_id: o.name for o in w.objects}
        if task == "place-securely":
            assert obs.instance_names == {**ids, len(w.objects) + 1: "target"}
            kp = propose_keypoints(obs)
            on = kp.xyz[[i for i, n in enumerate(kp.object_names) if n == "target"]]
            assert len(on) >= 3
            # they lie on the table, on the mark (within its radius plus the ring's width)
            assert np.all(np.abs(on[:, 2]) < 0.003)
            r = np.linalg.norm(on[:, :2] - np.array(w.params["target_xy"]), axis=1)
            assert np.all(r <= w.params["target_radius"] + 0.006)
        else:
            assert obs.instance_names == ids
            assert set(np.unique(obs.instance_masks)) <= {0, *ids}
