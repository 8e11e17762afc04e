"""The building blocks of the scripted rollouts: per-frame ground truth (`Motion`), the timing of a
grasp, a two-finger gripper carrying an object, and the pick-carry-place script shared by stack,
place-securely, open-lid and the wrong-object defect (docs/tasks.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.sim import _geometry as geo
from pipeline.sim import _motion as mo
from pipeline.sim._render import GRIPPER_OPEN
from pipeline.sim._world import WorldSpec

APPROACH_HEIGHT = 0.50  # the gripper starts this far above its grasp, out of the camera's view


RETREAT_HEIGHT = 0.30


DOWN = np.diag([1.0, -1.0, -1.0])  # a top-down grasp frame: x closing, z approach (down)


@dataclass
class Motion:
    """Per-frame ground truth of one rollout."""

    poses: np.ndarray  # (M, T, 4, 4)
    deform: np.ndarray  # (M, T, 3, 3)
    visible: np.ndarray  # (M, T) bool
    ee: np.ndarray  # (T, 4, 4) gripper TCP
    width: np.ndarray  # (T,) finger opening, metres
    gain: np.ndarray  # (T,) brightness
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class Timing:
    """When, as a fraction of the rollout, the gripper grasps, carries, releases and is done."""

    s_grasp: float  # gripper reaches the grasp
    s_carry: float  # fingers closed, the object starts to move
    s_release: float  # the object is let go (release tasks)
    s_done: float  # fingers open again


def timing(rng: np.random.Generator) -> Timing:
    """A seeded, slightly jittered timing of the grasp-carry-release script."""
    sg = rng.uniform(0.15, 0.22)
    sr = rng.uniform(0.78, 0.84)
    return Timing(sg, sg + 0.05, sr, sr + 0.05)


def grasp_top(T_obj: np.ndarray, top: float, depth: float = 0.012) -> np.ndarray:
    """Top-down grasp pose at the object's top centre (TCP `depth` below the top), fingers along x."""
    yaw = np.arctan2(T_obj[1, 0], T_obj[0, 0])
    p = T_obj[:3, 3] + np.array([0.0, 0.0, top - depth])
    return geo.pose(geo.rot_z(yaw) @ DOWN, p)


def gripper(s: np.ndarray, tm: Timing, T_grasp: np.ndarray, carried: np.ndarray, width: float, release: bool):
    """(ee (T,4,4), width (T,)): approach from above, close, carry (`carried` = ee poses during the
    carry), open and retreat if `release`."""
    ee = carried.copy()
    before = s < tm.s_grasp
    u = s[before] / tm.s_grasp
    ee[before] = T_grasp
    ee[before, 2, 3] += APPROACH_HEIGHT * (1.0 - mo.smooth(u)) ** 1.5
    hold = (s >= tm.s_grasp) & (s < tm.s_carry)
    ee[hold] = T_grasp
    w = np.full(len(s), GRIPPER_OPEN)
    close = (s >= tm.s_grasp)
    w[close] = GRIPPER_OPEN + (width - GRIPPER_OPEN) * np.clip((s[close] - tm.s_grasp) / (tm.s_carry - tm.s_grasp), 0, 1)
    if release:
        after = s >= tm.s_release
        T_rel = carried[np.argmax(after)] if after.any() else carried[-1]
        ee[after] = T_rel
        w[after] = width + (GRIPPER_OPEN - width) * np.clip((s[after] - tm.s_release) / (tm.s_done - tm.s_release), 0, 1)
        up = s >= tm.s_done
        ee[up, 2, 3] += RETREAT_HEIGHT * mo.smooth((s[up] - tm.s_done) / max(1.0 - tm.s_done, 1e-6)) ** 1.3
    return ee, w


def carried_ee(obj_poses: np.ndarray, T_obj0: np.ndarray, T_grasp: np.ndarray) -> np.ndarray:
    """(T, 4, 4) gripper poses that carry the grasp along the object's poses."""
    T_obj_grasp = geo.inv_pose(T_obj0) @ T_grasp
    return obj_poses @ T_obj_grasp


def split(tm: Timing, fractions: list[float], end: float | None = None) -> list[float]:
    """Times dividing the carry window [s_carry, end or s_release] at the given fractions."""
    e = tm.s_release if end is None else end
    return [tm.s_carry + f * (e - tm.s_carry) for f in fractions]


def rand_dir(rng: np.random.Generator) -> np.ndarray:
    """A random horizontal unit direction."""
    a = rng.uniform(0, 2 * np.pi)
    return np.array([np.cos(a), np.sin(a), 0.0])


def top(world: WorldSpec, m: int, T: np.ndarray | None = None) -> float:
    """World height of object m's top at pose T (its current pose by default)."""
    o = world.objects[m]
    T = o.pose if T is None else T
    return float(T[2, 3] + o.height())


def carry(world, s, tm, m, T_grasp, width, legs, R_final, release, riders=()):
    """Object m (and `riders`, which ride on it) carried along `legs` (polylines of the origin, each
    leg timed on its own, its share of the carry window proportional to its length); the last leg turns
    it to R_final."""
    T0 = world.objects[m].pose
    legs = [np.asarray(leg, dtype=np.float64) for leg in legs]
    end = tm.s_release if release else 0.9
    # Each leg gets a share of the carry window proportional to its length, so the object moves at
    # a steady pace rather than rushing the long transfer in the time of the short lift.
    lengths = np.array([max(float(np.sum(np.linalg.norm(np.diff(leg, axis=0), axis=1))), 0.03) for leg in legs])
    cuts = split(tm, list(np.concatenate([[0.0], np.cumsum(lengths) / lengths.sum()])), end)
    R0 = T0[:3, :3]
    segs = [mo.Segment(cuts[k], cuts[k + 1], leg, R0, R_final if k == len(legs) - 1 else R0)
            for k, leg in enumerate(legs)]
    P = mo.path_poses(s, T0, segs)
    poses = np.repeat(world.initial_poses()[:, None], len(s), axis=1)
    poses[m] = P
    rel = P @ geo.inv_pose(T0)
    for r in riders:
        poses[r] = rel @ world.objects[r].pose
    ee, w = gripper(s, tm, T_grasp, carried_ee(P, T0, T_grasp), width, release)
    return poses, ee, w


def legs(points) -> list[np.ndarray]:
    """Consecutive waypoints as one straight leg each."""
    P = np.asarray(points, dtype=np.float64)
    return [P[k:k + 2] for k in range(len(P) - 1)]


def pick_place(world, s, tm, rng, m, final_xyz, lift_z, release=True, riders=(), yaw_jitter_deg=4.0,
                via=None):
    """Lift object m straight up to lift_z, carry it (through `via` if given) and lower it onto final_xyz."""
    T0 = world.objects[m].pose
    start = T0[:3, 3]
    final = np.asarray(final_xyz, dtype=np.float64)
    up = np.array([start[0], start[1], lift_z])
    above = np.array([final[0], final[1], max(lift_z, final[2])])
    transfer = np.array([up] + ([] if via is None else list(via)) + [above], dtype=np.float64)
    legs = [mo.line(start, up), transfer, mo.line(above, final)]
    R_final = geo.rot_z(np.radians(rng.uniform(-yaw_jitter_deg, yaw_jitter_deg))) @ T0[:3, :3]
    T_grasp = grasp_top(T0, world.objects[m].height())
    return carry(world, s, tm, m, T_grasp, width_across(world, m), legs, R_final, release, riders)


def width_across(world: WorldSpec, m: int) -> float:
    """Width of the object's top part across its x axis (the fingers' closing width)."""
    p = max(world.objects[m].parts, key=lambda q: q.offset[2] + geo.part_top(q.kind, q.size))
    return float(p.size[0] if p.kind == "box" else 2 * p.size[0])


def final_on_support(world, poses_static, m, xy, exclude=()) -> float:
    """Origin height that rests object m (unrotated) on the support under xy."""
    return mo.support_below(world, poses_static, np.asarray(xy), 10.0, {m, *exclude})
