"""The simulated controller's motion model: queued commands, the joint paths they become, and how the
arm follows a ServoJ stream.

A motion is a piecewise-linear joint reference reached at cumulative times. MovJ and ServoJ are one
joint-linear piece; MovL samples the Cartesian line (position linear, orientation by slerp) every
MOVL_STEP_M / MOVL_STEP_RAD and solves IK at each sample from the previous one. MovJ and MovL move the
arm along their reference exactly (constant joint velocity, no acceleration phase). Under ServoJ the
arm *follows* the reference with each joint's acceleration limited to SERVO_QDD_MAX (`follow`): a stream
within that limit is tracked closely, a stream that asks for more makes the arm lag and overshoot, which
shows up as tracking error. Joints rad, times s, flange poses (4, 4) in the base frame.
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
# The simulated arm's joint acceleration under ServoJ, rad/s^2. An assumption (the notes give no figure):
# four times the rated 135 deg/s per second (full rated speed from rest in 0.25 s), eight times the
# plan's conservative default, so a planned stream is tracked closely and an unramped one is not.
SERVO_QDD_MAX = np.full(6, 4.0 * np.deg2rad(135.0))
SERVO_SETTLED_RAD = 1e-9  # the arm has caught up with a stopped reference this close (and is then placed on it)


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
    servo: bool = False  # a ServoJ piece: the arm follows it with limited acceleration (`follow`)

    @property
    def duration(self) -> float:
        """Seconds from the segment's start to its last sample."""
        return float(self.ts[-1])

    def at(self, t: float) -> np.ndarray:
        """Joints (6,) at `t` s into the segment."""
        return np.array([np.interp(t, self.ts, self.qs[:, j]) for j in range(6)])


def joint_segment(cid: int, q0: np.ndarray, q1: np.ndarray, duration: float, servo: bool = False) -> MotionSegment:
    """One joint-linear piece from q0 to q1 (6,) over `duration` s (at least 0)."""
    return MotionSegment(cid, np.stack([q0.copy(), q1]), np.array([0.0, max(duration, 0.0)]), servo=servo)


def follow(q: np.ndarray, qd: np.ndarray, ref: np.ndarray, ref_qd: np.ndarray, dt: float,
           qdd_max: np.ndarray, qd_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of dt s of the arm following a joint reference with limited acceleration (per joint).

    `ref` is the reference at the end of the step and `ref_qd` its velocity over the step. The arm asks
    for ref_qd plus a correction that closes the error e it started the step with in one step, but no
    faster than it can still brake from within |e| (the discrete form of sqrt(2 a |e|): stepping v, v - a dt,
    ... covers v^2 / 2a + v dt / 2); the velocity change is then clipped to qdd_max * dt and the velocity
    to qd_max. Semi-implicit Euler. All (6,); returns (q, qd) at the end of the step.
    """
    if dt <= 0:
        return q.copy(), qd.copy()
    e = ref - ref_qd * dt - q
    brake = qdd_max * (np.sqrt(dt * dt / 4.0 + 2.0 * np.abs(e) / qdd_max) - dt / 2.0)
    correction = np.sign(e) * np.minimum(np.abs(e) / dt, brake)
    want = ref_qd + correction
    qd_new = np.clip(qd + np.clip(want - qd, -qdd_max * dt, qdd_max * dt), -qd_max, qd_max)
    return q + qd_new * dt, qd_new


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
