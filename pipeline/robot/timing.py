"""A trial's joint path between waypoints (`densify`, `joint_line`), its time parametrisation with TOPP-RA
(the `toppra` package) sampled at the ServoJ period (`parametrise`), and the finite-difference kinematics
of a sampled joint stream (`stream_kinematics`).

The path is a timeline of items: a *move* (joint waypoints, (n, 6) rad, from IK; for a Cartesian
segment the knots `spline_knots` picks) is parametrised rest-to-rest by TOPP-RA on a cubic spline
through its waypoints (chord-length parameter); a *hold* keeps the joints still for a dwell (the
gripper actions). Every move starts and ends at rest, so
segments join with zero velocity.

What is bounded, at every gridpoint of TOPP-RA and then checked on a 2 ms grid of the result (a
uniform time dilation fixes any overshoot between gridpoints):
- each joint's velocity and acceleration;
- the TCP speed: toppra has no Cartesian constraint, so `_tcp_speed_constraint` bounds the path
  velocity at each gridpoint, s_dot <= v_max / |dp/ds| with dp/ds = J_v(q(s)) q'(s) (the TCP
  Jacobian's linear rows). TOPP-RA accepts it as a bound on x = s_dot^2.

What is not bounded: jerk. TOPP-RA's profile has piecewise-constant path acceleration, so a joint's
acceleration may switch between -a_max and +a_max from one servo sample to the next; the jerk of a
sampled stream is at most about 2 a_max / period. `stream_kinematics` measures it.

Because the continuous trajectory is C1 with bounded second derivative, the sampled stream's first and
second differences (velocity, acceleration) never exceed the continuous maxima. SI units (rad, m, s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.core.geometry import matrix_to_rotvec, rotvec_to_matrix
from pipeline.robot.model import Nova2Model

CHECK_DT_S = 0.002  # the result is checked against the limits on this time grid
TOPP_MARGIN = 0.97  # TOPP-RA plans to this fraction of each limit (discretisation slack)
MIN_GRIDPOINTS = 60
SHORT_PATH_RAD = 1e-6  # a shorter move is one step to its end (TOPP-RA refuses very short paths)


@dataclass(frozen=True, eq=False)
class Limits:
    """Kinematic limits: qd (6,) rad/s, qdd (6,) rad/s^2, tcp_speed m/s."""

    qd: np.ndarray
    qdd: np.ndarray
    tcp_speed: float


@dataclass(frozen=True, eq=False)
class Move:
    """Dense joint waypoints Q (n, 6) rad, traversed rest-to-rest; `segment` is the program's index."""

    Q: np.ndarray
    segment: int


@dataclass(frozen=True, eq=False)
class Hold:
    """Joints q (6,) held still for `duration_s` (a gripper action)."""

    q: np.ndarray
    segment: int
    duration_s: float


@dataclass(frozen=True, eq=False)
class Timed:
    """A timeline sampled at the period: t (K,) s, q (K, 6) rad, segment (K,) program index, starts (I,) s
    the start time of each timeline item, in order."""

    t: np.ndarray
    q: np.ndarray
    segment: np.ndarray
    starts: np.ndarray


@dataclass(frozen=True, eq=False)
class StreamKinematics:
    """Finite differences of a joint stream sent at `period`, at rest before its first and after its last
    command (two copies of each end): qd (K+3, 6) rad/s, qdd (K+2, 6) rad/s^2, qddd (K+1, 6) rad/s^3;
    tcp_speed (K-1,) m/s between consecutive commands."""

    qd: np.ndarray
    qdd: np.ndarray
    qddd: np.ndarray
    tcp_speed: np.ndarray


def stream_kinematics(q, period: float, model: Nova2Model | None = None) -> StreamKinematics:
    """Velocity, acceleration and jerk per joint of the stream q (K, 6), and the TCP speed when `model`
    is given (else an empty array)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 6)
    padded = np.concatenate([q[:1], q[:1], q, q[-1:], q[-1:]])
    qd = np.diff(padded, axis=0) / period
    qdd = np.diff(qd, axis=0) / period
    qddd = np.diff(qdd, axis=0) / period
    tcp = np.zeros(0)
    if model is not None and len(q) > 1:
        tcp = np.linalg.norm(np.diff(model.fk_batch(q)[:, :3, 3], axis=0), axis=1) / period
    return StreamKinematics(qd, qdd, qddd, tcp)


# The path between waypoints -----------------------------------------------------------------------


def densify(T_seq: np.ndarray, step_m: float, rot_step_rad: float) -> np.ndarray:
    """Straight lines (linear position, geodesic rotation) between poses, steps no larger than the limits.

    Returns (M, 4, 4) starting with T_seq[0]; poses closer than 1 um / 1 urad to the previous are dropped.
    """
    out = [T_seq[0]]
    for A, B in zip(T_seq[:-1], T_seq[1:]):
        dp = B[:3, 3] - A[:3, 3]
        w = matrix_to_rotvec(A[:3, :3].T @ B[:3, :3])
        if np.linalg.norm(dp) < 1e-6 and np.linalg.norm(w) < 1e-6:
            continue
        n = max(1, int(np.ceil(max(np.linalg.norm(dp) / step_m, np.linalg.norm(w) / rot_step_rad))))
        for s in np.arange(1, n + 1) / n:
            T = np.eye(4)
            T[:3, :3] = A[:3, :3] @ rotvec_to_matrix(s * w)
            T[:3, 3] = A[:3, 3] + s * dp
            out.append(T)
    return np.stack(out)


def joint_line(q0: np.ndarray, q1: np.ndarray, step: float) -> np.ndarray:
    """Joint-space line q0 -> q1 without q0, steps no larger than `step` (M, 6)."""
    n = max(1, int(np.ceil(np.max(np.abs(q1 - q0)) / step)))
    return q0 + (q1 - q0) * (np.arange(1, n + 1) / n)[:, None]


def spline_knots(T_seq: np.ndarray, pinned: np.ndarray, step_m: float, rot_step_rad: float) -> np.ndarray:
    """Indices of the poses T_seq (n, 4, 4) of a dense path that the timed spline passes through: the
    `pinned` ones (n,) bool (the program's own targets), both ends, and between them poses no more than
    step_m / rot_step_rad apart along the path. A spline through every 5 mm point of a polyline keeps its
    corners sharp (and TOPP-RA then nearly stops at each); through these it rounds them."""
    d = np.zeros(len(T_seq))
    for i in range(1, len(T_seq)):
        A, B = T_seq[i - 1], T_seq[i]
        d[i] = max(np.linalg.norm(B[:3, 3] - A[:3, 3]) / step_m,
                   np.linalg.norm(matrix_to_rotvec(A[:3, :3].T @ B[:3, :3])) / rot_step_rad)
    keep, since = [0], 0.0
    for i in range(1, len(T_seq)):
        since += d[i]
        if i == len(T_seq) - 1 or pinned[i] or since + d[i + 1] > 1.0:
            keep.append(i)
            since = 0.0
    return np.asarray(keep)


# TOPP-RA ------------------------------------------------------------------------------------------


def _tcp_speed_constraint(model: Nova2Model, v_max: float):
    """A toppra LinearConstraint bounding the path velocity so that the TCP moves at most v_max m/s."""
    from toppra.constraint import LinearConstraint  # heavy: toppra imports matplotlib.pyplot (about 1.5 s)

    class TcpSpeedConstraint(LinearConstraint):
        """x = s_dot^2 <= (v_max / |J_v(q(s)) q'(s)|)^2 at each gridpoint."""

        def __init__(self):
            super().__init__()
            self.dof = 6

        def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
            qs, dqs = path(gridpoints), path(gridpoints, 1)
            dp = np.array([np.linalg.norm(model.jacobian(q)[:3] @ dq) for q, dq in zip(qs, dqs)])
            xmax = np.where(dp > 1e-9, (v_max / np.maximum(dp, 1e-9)) ** 2, 1e12)
            xbound = np.stack([np.zeros_like(xmax), np.minimum(xmax, 1e12)], axis=1)
            return None, None, None, None, None, None, xbound

    return TcpSpeedConstraint()


def _gridpoints(ss: np.ndarray) -> np.ndarray:
    """The waypoints' path parameters and the midpoints between them, at least MIN_GRIDPOINTS in all."""
    grid = np.concatenate([ss, (ss[:-1] + ss[1:]) / 2])
    if len(grid) < MIN_GRIDPOINTS:
        grid = np.concatenate([grid, np.linspace(ss[0], ss[-1], MIN_GRIDPOINTS)])
    return np.unique(grid)


def _peak_ratio(model: Nova2Model, traj, duration: float, limits: Limits) -> float:
    """The largest of velocity / limit, sqrt(acceleration / limit) and TCP speed / limit over the result."""
    t = np.linspace(0.0, duration, max(3, int(np.ceil(duration / CHECK_DT_S)) + 1))
    q, qd, qdd = traj(t), traj(t, 1), traj(t, 2)
    v = np.array([np.linalg.norm(model.jacobian(a)[:3] @ b) for a, b in zip(q, qd)])
    return float(max(np.max(np.abs(qd) / limits.qd), np.sqrt(np.max(np.abs(qdd) / limits.qdd)),
                     np.max(v) / limits.tcp_speed))


@dataclass(frozen=True, eq=False)
class MoveProfile:
    """A move's time-parametrised joints: q(t) (6,) per t in [0, duration] s, held at the ends outside.

    Q (n, 6) the waypoints; traj the toppra trajectory (None: no motion, the joints stay at Q[-1]),
    slowed uniformly by `dilation` (>= 1) to the limits it overshot between gridpoints."""

    Q: np.ndarray
    traj: Any = None
    dilation: float = 1.0
    duration: float = 0.0

    def __call__(self, t: np.ndarray) -> np.ndarray:
        if self.traj is None:
            return np.repeat(self.Q[-1][None], len(t), 0)
        tt = np.clip(t, 0.0, self.duration) / self.dilation
        return self.traj(tt)


def parametrise_move(model: Nova2Model, Q, limits: Limits) -> MoveProfile:
    """TOPP-RA rest-to-rest over the joint waypoints Q (n, 6), within `limits`.

    Raises RuntimeError when TOPP-RA finds no parametrisation (it names the return code)."""
    import toppra  # heavy: toppra imports matplotlib.pyplot (about 1.5 s)
    import toppra.algorithm  # heavy: as above
    import toppra.constraint  # heavy: as above

    Q = np.asarray(Q, dtype=np.float64).reshape(-1, 6)
    step = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-9])
    Q = Q[keep]
    ss = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Q, axis=0), axis=1))])
    if len(Q) < 2 or ss[-1] < SHORT_PATH_RAD:
        return MoveProfile(Q)
    path = toppra.SplineInterpolator(ss, Q)
    constraints = [
        toppra.constraint.JointVelocityConstraint(TOPP_MARGIN * limits.qd),
        toppra.constraint.JointAccelerationConstraint(TOPP_MARGIN * limits.qdd),
        _tcp_speed_constraint(model, TOPP_MARGIN * limits.tcp_speed),
    ]
    algo = toppra.algorithm.TOPPRA(constraints, path, gridpoints=_gridpoints(ss), solver_wrapper="seidel",
                                   parametrizer="ParametrizeConstAccel")
    traj = algo.compute_trajectory(0.0, 0.0)
    if traj is None:
        raise RuntimeError(f"TOPP-RA found no time parametrisation of a {len(Q)}-waypoint joint path "
                           f"({algo.problem_data.return_code}).")
    base = float(traj.duration)
    dilation = max(1.0, _peak_ratio(model, traj, base, limits) * (1 + 1e-6))
    return MoveProfile(Q, traj, dilation, base * dilation)


def parametrise(model: Nova2Model, items: list[Move | Hold], limits: Limits, period: float) -> Timed:
    """Time-parametrise a timeline of moves and holds and sample it at `period`.

    Samples are at t_k = k * period; the last lands on or after the end. A sample at an item boundary
    belongs to the later item (the arm is at rest there). Returns the samples and each item's start.
    """
    profiles, starts, t_end = [], [], 0.0
    for it in items:
        starts.append(t_end)
        prof = parametrise_move(model, it.Q, limits) if isinstance(it, Move) else None
        profiles.append(prof)
        t_end += prof.duration if prof is not None else float(it.duration_s)
    starts_a = np.asarray(starts)
    K = int(np.ceil(t_end / period - 1e-9)) + 1
    t = np.arange(K) * period
    q = np.zeros((K, 6))
    seg = np.zeros(K, dtype=int)
    owner = np.clip(np.searchsorted(starts_a, t + 1e-12, side="right") - 1, 0, len(items) - 1)
    for i, (it, prof) in enumerate(zip(items, profiles)):
        idx = np.flatnonzero(owner == i)
        if len(idx) == 0:
            continue
        q[idx] = prof(t[idx] - starts_a[i]) if prof is not None else it.q
        seg[idx] = it.segment
    last = items[-1]
    q[-1] = profiles[-1].Q[-1] if profiles[-1] is not None else last.q  # on or after the end: at rest there
    return Timed(t, q, seg, starts_a)
