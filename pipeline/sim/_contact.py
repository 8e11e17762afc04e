"""Contacts along an executed motion: the gripper trajectory sampled at the controller's servo period,
and how deep the gripper or a carried object goes into another body (an object of the world or the table).

The depth between two bodies is measured both ways: the deepest surface sample of one inside the other's
primitives (distance to the nearest face), or of the other inside the first, whichever is larger, so a thin
finger inside a block and a small knob inside the palm are both seen. The table is the half-space z < 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from pipeline.core.config import SERVO_PERIOD_S, TCP_SPEED_MAX_M_S
from pipeline.sim import _geometry as geo
from pipeline.sim._render import gripper_boxes
from pipeline.sim._world import WorldSpec

SAMPLE_SPACING_M = 0.008  # surface samples of the gripper's boxes
_SAME_TIME_S = 1e-6  # a servo tick this close to a pose's time is that pose


@dataclass(frozen=True, eq=False)
class Motion:
    """A pose sequence sampled at the servo period.

    T_world_ee (S, 4, 4) samples; t_s (S,) their times; segment (S,) index of the last pose at or before each
    sample; pose_sample (T,) the sample that is each pose (the poses are samples, unchanged); pose_t_s (T,)
    the poses' times; timing "given" (the caller's timestamps) or "constant-rate"; pose_period_s the time
    between poses under a constant rate (NaN when given).
    """

    T_world_ee: np.ndarray
    t_s: np.ndarray
    segment: np.ndarray
    pose_sample: np.ndarray
    pose_t_s: np.ndarray
    timing: str
    pose_period_s: float
    servo_period_s: float


def constant_pose_period(T_world_ee: np.ndarray, points_tcp: np.ndarray, servo_period_s: float = SERVO_PERIOD_S,
                         speed_m_s: float = TCP_SPEED_MAX_M_S) -> float:
    """Time between consecutive poses (s) for a trajectory that carries no timestamps.

    The poses of a retargeted or optimised `Trajectory` are one per video frame, with no time of their own,
    and the robot does not replay the video's frame rate (its plan is speed-limited). So the rate is constant
    and the fastest one the controller could follow uniformly: no point of `points_tcp` (the gripper and the
    object it holds, in the TCP frame) moves between two consecutive poses faster than the controller's TCP
    speed limit, and no faster than one pose per servo period. A servo sample then moves no such point much
    more than speed x period (7.5 mm on the Nova 2; exactly at most that for a translation: a rotation's arc is
    longer than its chord), so a sweep through an object between two poses is seen.
    """
    if len(T_world_ee) < 2:
        return float(servo_period_s)
    P = np.einsum("tij,nj->tni", T_world_ee[:, :3, :3], points_tcp) + T_world_ee[:, None, :3, 3]
    step = float(np.linalg.norm(np.diff(P, axis=0), axis=2).max())
    return max(float(servo_period_s), step / float(speed_m_s))


def sample_motion(T_world_ee: np.ndarray, *, t_s: np.ndarray | None = None, points_tcp: np.ndarray | None = None,
                  servo_period_s: float = SERVO_PERIOD_S, speed_m_s: float = TCP_SPEED_MAX_M_S) -> Motion:
    """The poses and every servo tick between them: positions linear, rotations by slerp.

    The time between poses is `t_s` (T,) when the trajectory has its own timing (the controller's executed
    stream does), else the constant rate of `constant_pose_period` for `points_tcp` (default: the TCP only).
    Ticks lie on the grid t_s[0] + k * servo_period_s; every pose is a sample too.
    """
    T_world_ee = np.asarray(T_world_ee, dtype=np.float64)
    n = len(T_world_ee)
    if t_s is not None:
        t_pose = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if len(t_pose) != n:
            raise ValueError(f"execute: t_s should have one time per pose ({n}), got {len(t_pose)}")
        if n > 1 and not (np.diff(t_pose) > 0).all():
            raise ValueError("execute: t_s should be strictly increasing")
        timing, period = "given", float("nan")
    else:
        pts = np.zeros((1, 3)) if points_tcp is None else np.asarray(points_tcp, dtype=np.float64)
        period = constant_pose_period(T_world_ee, pts, servo_period_s, speed_m_s)
        t_pose, timing = period * np.arange(n), "constant-rate"
    if n == 1:
        return Motion(T_world_ee.copy(), t_pose.copy(), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64),
                      t_pose, timing, period, float(servo_period_s))
    ticks = t_pose[0] + servo_period_s * np.arange(int(np.floor((t_pose[-1] - t_pose[0]) / servo_period_s)) + 1)
    near = np.abs(ticks[:, None] - t_pose[None]).min(axis=1) <= _SAME_TIME_S
    t = np.sort(np.concatenate([t_pose, ticks[~near]]))
    pose_sample = np.searchsorted(t, t_pose)
    seg = np.clip(np.searchsorted(t_pose, t, side="right") - 1, 0, n - 2)
    u = ((t - t_pose[seg]) / (t_pose[seg + 1] - t_pose[seg]))[:, None]
    out = np.repeat(np.eye(4)[None], len(t), axis=0)
    out[:, :3, 3] = (1.0 - u) * T_world_ee[seg, :3, 3] + u * T_world_ee[seg + 1, :3, 3]
    out[:, :3, :3] = Slerp(t_pose, Rotation.from_matrix(T_world_ee[:, :3, :3]))(t).as_matrix()
    out[pose_sample] = T_world_ee  # the poses themselves, bit for bit
    seg = np.searchsorted(t_pose, t, side="right") - 1
    return Motion(out, t, seg, pose_sample, t_pose, timing, period, float(servo_period_s))


def gripper_boxes_tcp(width: float) -> list[tuple[np.ndarray, tuple[float, ...]]]:
    """The fingers' and the palm's boxes (pose in the TCP frame, size): the bodies the contact check uses."""
    return gripper_boxes(np.eye(4), width)[:3]


def gripper_points_tcp(width: float) -> np.ndarray:
    """(N, 3) surface samples of the fingers and the palm in the TCP frame."""
    return np.concatenate([geo.apply(Tb, geo.part_samples("box", size, spacing=SAMPLE_SPACING_M))
                           for Tb, size in gripper_boxes_tcp(width)])


class ContactProbe:
    """Penetration depths (m, <= 0 when apart) between the gripper, the objects of a world and the table."""

    def __init__(self, world: WorldSpec) -> None:
        self.world = world
        self.local_points = [o.local_points() for o in world.objects]
        self._gripper: dict[float, tuple[np.ndarray, list]] = {}

    def _gripper_at(self, width: float) -> tuple[np.ndarray, list]:
        key = round(float(width), 9)
        if key not in self._gripper:
            self._gripper[key] = (gripper_points_tcp(width), gripper_boxes_tcp(width))
        return self._gripper[key]

    def points(self, m: int, T: np.ndarray) -> np.ndarray:
        """(N, 3) world surface samples of object m at pose T."""
        return geo.apply(T, self.local_points[m])

    def gripper_points(self, T_world_ee: np.ndarray, width: float) -> np.ndarray:
        """(N, 3) world surface samples of the fingers and the palm."""
        return geo.apply(T_world_ee, self._gripper_at(width)[0])

    def into_object(self, m: int, T: np.ndarray, pts_world: np.ndarray) -> float:
        """Deepest penetration of world points into object m at pose T (tubes: wall and floor)."""
        loc = geo.apply(geo.inv_pose(T), pts_world)
        return max(float(geo.penetration(p.kind, p.size, loc - np.array(p.offset)).max())
                   for p in self.world.objects[m].parts)

    def into_gripper(self, T_world_ee: np.ndarray, width: float, pts_world: np.ndarray) -> float:
        """Deepest penetration of world points into the fingers' and palm's boxes."""
        loc = geo.apply(geo.inv_pose(T_world_ee), pts_world)
        return max(float(geo.penetration("box", size, geo.apply(geo.inv_pose(Tb), loc)).max())
                   for Tb, size in self._gripper_at(width)[1])

    @staticmethod
    def into_table(pts_world: np.ndarray) -> float:
        """Depth of the lowest point below the table top (z = 0)."""
        return float(-pts_world[:, 2].min())

    def gripper_object(self, T_world_ee: np.ndarray, width: float, m: int, T: np.ndarray) -> float:
        """Penetration between the gripper and object m, both ways."""
        return max(self.into_object(m, T, self.gripper_points(T_world_ee, width)),
                   self.into_gripper(T_world_ee, width, self.points(m, T)))

    def object_object(self, a: int, Ta: np.ndarray, b: int, Tb: np.ndarray) -> float:
        """Penetration between objects a and b, both ways."""
        return max(self.into_object(b, Tb, self.points(a, Ta)), self.into_object(a, Ta, self.points(b, Tb)))
