"""Motion primitives shared by the rollout scripts and the executor: timed pose paths, supports,
the stapler hinge, and the hammer-block push."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.sim import _geometry as geo
from pipeline.sim._world import WorldSpec, arm_pose


def smooth(u: np.ndarray | float) -> np.ndarray:
    """Smoothstep on [0, 1] (zero velocity at both ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass
class Segment:
    """Move the object's origin along `points` and rotate from R0 to R1 over times [s0, s1]."""

    s0: float
    s1: float
    points: np.ndarray  # (P, 3) polyline of the origin
    R0: np.ndarray
    R1: np.ndarray


def path_poses(s: np.ndarray, T0: np.ndarray, segments: list[Segment]) -> np.ndarray:
    """(T, 4, 4) poses at normalised times `s` (T,): T0 before the first segment, then each segment
    with smoothstep timing, holding the last reached pose between and after segments."""
    out = np.repeat(T0[None], len(s), axis=0)
    last = T0.copy()
    for seg in segments:
        P = np.asarray(seg.points, dtype=np.float64)
        L = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
        rv = Rotation.from_matrix(seg.R0.T @ seg.R1).as_rotvec()
        dur = max(seg.s1 - seg.s0, 1e-9)
        after = s >= seg.s0
        u = smooth((s[after] - seg.s0) / dur)
        if L[-1] > 1e-12:
            pos = np.stack([np.interp(u * L[-1], L, P[:, k]) for k in range(3)], 1)
        else:
            pos = np.repeat(P[:1], len(u), axis=0)
        R = seg.R0[None] @ Rotation.from_rotvec(u[:, None] * rv[None]).as_matrix()
        block = np.repeat(np.eye(4)[None], len(u), axis=0)
        block[:, :3, :3] = R
        block[:, :3, 3] = pos
        out[after] = block
        last = block[-1] if len(block) else last
    return out


def line(a, b) -> np.ndarray:
    """A two-point polyline from a to b."""
    return np.array([a, b], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# Supports and settling
# ----------------------------------------------------------------------------------------------


def lowest_z(world: WorldSpec, m: int, T: np.ndarray) -> float:
    """Lowest world z of object m's vertices at pose T."""
    return float(geo.apply(T, world.objects[m].local_vertices())[:, 2].min())


def support_below(world: WorldSpec, poses: np.ndarray, xy: np.ndarray, z_max: float, exclude: set[int]) -> float:
    """Height of the highest top surface under `xy` that is at most `z_max` (the table is 0)."""
    best = 0.0
    for m, o in enumerate(world.objects):
        if m in exclude:
            continue
        T = poses[m]
        if T[2, 2] < 0.98:
            continue
        for p in o.parts:
            loc = (np.array([xy[0], xy[1], 0.0]) - T[:3, 3]) @ T[:3, :3] - np.array(p.offset)
            if p.kind == "box":
                inside = abs(loc[0]) <= p.size[0] / 2 and abs(loc[1]) <= p.size[1] / 2
            else:
                inside = np.hypot(loc[0], loc[1]) <= p.size[0]
            top = T[2, 3] + p.offset[2] + geo.part_top(p.kind, p.size)
            if inside and top <= z_max + 1e-6:
                best = max(best, top)
    return best


def settle(world: WorldSpec, poses: np.ndarray, m: int, max_tilt_deg: float = 25.0) -> np.ndarray:
    """Pose of object m after it is let go: levelled if nearly upright, then dropped onto the highest
    support under its centre (another object's top or the table). It never moves up by more than
    5 mm, so an object released inside another stays there."""
    T = poses[m].copy()
    pts = geo.apply(T, world.objects[m].local_points())
    for k, o in enumerate(world.objects):
        if k != m:
            loc = geo.apply(geo.inv_pose(poses[k]), pts)
            if max(float(geo.penetration(p.kind, p.size, loc - np.array(p.offset)).max()) for p in o.parts) > 0.003:
                return T  # stuck inside another object
    if geo.tilt_deg(T) <= max_tilt_deg:
        yaw = np.arctan2(T[1, 0], T[0, 0])
        T[:3, :3] = geo.rot_z(yaw)
    low = lowest_z(world, m, T)
    sup = support_below(world, poses, T[:2, 3], low + 0.005, {m})
    T[2, 3] += sup - low if sup - low < 0.005 else 0.0
    return T


# ----------------------------------------------------------------------------------------------
# Stapler hinge
# ----------------------------------------------------------------------------------------------


def hinge_frame(world: WorldSpec, T_base: np.ndarray) -> np.ndarray:
    """The world pose of the stapler's hinge for a base pose."""
    return T_base @ geo.pose(None, world.params["hinge_base"])


def arm_angle_pushed(world: WorldSpec, T_base: np.ndarray, theta: float, tcp: np.ndarray) -> tuple[float, bool]:
    """New arm angle (rad) when the TCP at `tcp` pushes on the arm's top; (angle, in contact).

    Only a TCP over the front part of the arm (30 %..105 % of its length from the hinge, within 1 cm
    of its sides) pushes; the arm angle can only go down (it stays where it is pushed), to 0 at most
    (closed).
    """
    La, Ha, Wa = world.params["arm_length"], world.params["arm_height"], world.params["arm_width"]
    p = geo.apply(geo.inv_pose(hinge_frame(world, T_base)), tcp[None])[0]  # hinge frame: x along arm, z up
    if not (0.3 * La <= p[0] <= 1.05 * La and abs(p[1]) <= Wa / 2 + 0.01):
        return theta, False

    def top(th: float) -> float:  # height of the arm's top surface above the hinge at p[0]
        return Ha / np.cos(th) + p[0] * np.tan(th)

    if p[2] >= top(theta):
        return theta, False
    if p[2] <= top(0.0):
        return 0.0, True
    lo, hi = 0.0, theta
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if top(mid) < p[2] else (lo, mid)
    return 0.5 * (lo + hi), True


def arm_top_point(world: WorldSpec, T_base: np.ndarray, theta: float, along: float) -> np.ndarray:
    """World point on the arm's top surface, `along` metres from the hinge, at arm angle theta."""
    T = arm_pose(T_base, world.params["hinge_base"], theta)
    return geo.apply(T, np.array([[along, 0.0, world.params["arm_height"]]]))[0]


# ----------------------------------------------------------------------------------------------
# Hammer strike: the block is pushed along the head's motion by its penetration
# ----------------------------------------------------------------------------------------------


def head_points(world: WorldSpec) -> np.ndarray:
    """(N, 3) samples of the hammer head in the hammer frame."""
    size = tuple(world.params["head_size"])
    return geo.part_samples("box", size, spacing=0.006) + np.array(world.params["head_local"])


def push_block(block_T: np.ndarray, block_size: tuple[float, ...], pts_prev: np.ndarray, pts_now: np.ndarray) -> tuple[np.ndarray, float]:
    """Block pose after the pusher points moved from pts_prev to pts_now; (pose, push distance).

    Points that end inside the block push it along their mean horizontal motion by the largest
    distance any of them is inside the block measured back along that motion.
    """
    move = pts_now - pts_prev
    move[:, 2] = 0.0
    Tinv = geo.inv_pose(block_T)
    loc = geo.apply(Tinv, pts_now)
    inside = geo.penetration("box", block_size, loc) > 0.0
    if not inside.any():
        return block_T, 0.0
    d = move[inside].mean(axis=0)
    n = np.linalg.norm(d)
    if n < 1e-6:
        return block_T, 0.0
    d /= n
    d_loc = block_T[:3, :3].T @ d
    push = float(geo.exit_distance_box(block_size, loc[inside], d_loc).max())
    out = block_T.copy()
    out[:3, 3] += d * push
    return out, push
