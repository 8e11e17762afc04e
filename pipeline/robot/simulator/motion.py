"""The simulated controller's motion model: queued commands and the joint paths they become.

A motion is a piecewise-linear joint path reached at cumulative times (constant joint velocity between
samples, no acceleration phase). MovJ and ServoJ are one joint-linear piece; MovL samples the Cartesian
line (position linear, orientation by slerp) every MOVL_STEP_M / MOVL_STEP_RAD and solves IK at each
sample from the previous one. Joints rad, times s, flange poses (4, 4) in the base frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from pipeline.robot.codes import ALARM_IK_OUT_OF_RANGE, ALARM_SINGULARITY

MOVL_STEP_M = 0.002  # MovL path sampling
MOVL_STEP_RAD = np.deg2rad(1.0)
MOVL_MAX_JUMP_RAD = 0.35  # a larger joint change between MovL samples is a singularity / branch flip


class MotionAlarm(Exception):
    """A motion that cannot start; `alarm` is the controller alarm id it raises."""

    def __init__(self, alarm: int):
        super().__init__(alarm)
        self.alarm = alarm


@dataclass
class QueuedCommand:
    """A command in the controller's motion queue, with its queue id."""

    id: int
    kind: str  # movj_joint | movj_pose | movl | servoj | tooldo | do
    q: np.ndarray | None = None
    T: np.ndarray | None = None  # flange target
    v: float = 100.0  # % of max speed
    speed_m_s: float | None = None
    t: float = 0.0
    io: tuple[int, int] = (0, 0)


@dataclass
class MotionSegment:
    """Active motion: a piecewise-linear joint path qs (N, 6) reached at cumulative times ts (N,)."""

    id: int
    qs: np.ndarray
    ts: np.ndarray
    elapsed: float = 0.0

    @property
    def duration(self) -> float:
        """Seconds from the segment's start to its last sample."""
        return float(self.ts[-1])

    def at(self, t: float) -> np.ndarray:
        """Joints (6,) at `t` s into the segment."""
        return np.array([np.interp(t, self.ts, self.qs[:, j]) for j in range(6)])


def joint_segment(cid: int, q0: np.ndarray, q1: np.ndarray, duration: float) -> MotionSegment:
    """One joint-linear piece from q0 to q1 (6,) over `duration` s (at least 0)."""
    return MotionSegment(cid, np.stack([q0.copy(), q1]), np.array([0.0, max(duration, 0.0)]))


def movl_segment(cid: int, q0: np.ndarray, T0: np.ndarray, T1: np.ndarray,
                 ik_flange: Callable, limit_alarm: Callable[[np.ndarray], int | None],
                 lin_m_s: float, rot_rad_s: float, qd_max: np.ndarray) -> MotionSegment:
    """The joint path of a MovL from joints q0 (6,) at flange pose T0 to flange pose T1.

    Args:
        ik_flange: (T_flange (4, 4), seed (6,)) -> an IK result with `reachable` and `q`.
        limit_alarm: joints (6,) -> the joint-limit alarm id, or None within the limits.
        lin_m_s, rot_rad_s: the linear and rotational speed; each sample's time is the largest of its
            linear, rotational and per-joint (`qd_max` (6,) rad/s) times.

    Raises MotionAlarm on an unreachable sample, a joint limit or a joint jump above MOVL_MAX_JUMP_RAD.
    """
    dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    ang = float((rots[1] * rots[0].inv()).magnitude())
    n = int(np.clip(max(np.ceil(dist / MOVL_STEP_M), np.ceil(ang / MOVL_STEP_RAD)), 1, 1000)) + 1
    s = np.linspace(0.0, 1.0, n)
    R = Slerp([0.0, 1.0], rots)(s).as_matrix()
    qs = [q0.copy()]
    for k in range(1, n):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[k], (1 - s[k]) * T0[:3, 3] + s[k] * T1[:3, 3]
        r = ik_flange(T, qs[-1])
        if not r.reachable:
            raise MotionAlarm(ALARM_IK_OUT_OF_RANGE)
        q = np.asarray(r.q, dtype=np.float64)
        bad = limit_alarm(q)
        if bad is not None:
            raise MotionAlarm(bad)
        if np.max(np.abs(q - qs[-1])) > MOVL_MAX_JUMP_RAD:
            raise MotionAlarm(ALARM_SINGULARITY)
        qs.append(q)
    qs = np.stack(qs)
    seg = np.maximum.reduce([
        np.full(n - 1, dist / (n - 1) / lin_m_s),
        np.full(n - 1, ang / (n - 1) / rot_rad_s),
        np.max(np.abs(np.diff(qs, axis=0)) / qd_max, axis=1),
    ])
    return MotionSegment(cid, qs, np.concatenate([[0.0], np.cumsum(seg)]))
