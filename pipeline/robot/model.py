"""Kinematic model of the Dobot Nova 2: forward kinematics, Jacobian and damped-least-squares IK.

The model loads ``nova2.urdf`` (written from the published kinematics) with pinocchio; pinocchio objects
stay inside this module. Frames: ``base`` is the robot's base_link (z up), ``flange`` is Link6, ``tcp``
is the tool point ``T_base_tcp = T_base_flange @ T_flange_tcp``. SI units throughout (m, rad, s).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from pipeline.robot.frames import tool_transform

URDF_PATH = Path(__file__).with_name("nova2.urdf")

JOINT_NAMES: tuple[str, ...] = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
LINK_NAMES: tuple[str, ...] = ("base_link", "Link1", "Link2", "Link3", "Link4", "Link5", "Link6")
Q_MAX = np.deg2rad([360.0, 180.0, 156.0, 360.0, 360.0, 360.0])
Q_MIN = -Q_MAX
QD_MAX = np.full(6, np.deg2rad(135.0))  # rad/s, every joint
TCP_SPEED_MAX = 1.6  # m/s
REACH_M = 0.625  # |a2| + |a3| + d5: shoulder axis to the flange in the arm plane
SHOULDER_Z_M = 0.2234  # the J2 axis crosses the base z axis this high


def _max_flange_distance() -> float:
    """Largest shoulder-to-flange distance: a2 + a3 in the arm plane, d5 and d6 swung by J5 (angle phi)."""
    phi = np.linspace(0.0, 2 * np.pi, 20001)
    in_plane = 0.505010 + np.sqrt(0.120**2 + (0.088004 * np.sin(phi)) ** 2)
    return float(np.max(np.hypot(in_plane, 0.1175 + 0.088004 * np.cos(phi))))


MAX_FLANGE_DIST_M = _max_flange_distance()  # about 0.667 m

# Standard DH of the same arm (a m, alpha rad, d m, theta offset rad); used to cross-check the URDF.
DH_TABLE = np.array(
    [
        [0.0, np.pi / 2, 0.2234, 0.0],
        [-0.280, 0.0, 0.0, -np.pi / 2],
        [-0.22501, 0.0, 0.0, 0.0],
        [0.0, np.pi / 2, 0.1175, -np.pi / 2],
        [0.0, -np.pi / 2, 0.120, 0.0],
        [0.0, 0.0, 0.088004, 0.0],
    ]
)

# Collision capsules per link in the link's own frame: (link, p0, p1, radius). They follow the URDF's
# primitive geometry (the fixed base is left out: it cannot move into anything).
LINK_CAPSULES: tuple[tuple[str, tuple[float, float, float], tuple[float, float, float], float], ...] = (
    ("Link1", (0.0, 0.0, -0.1434), (0.0, 0.0, 0.0), 0.055),
    ("Link1", (0.0, 0.04, 0.0), (0.0, -0.08, 0.0), 0.055),
    ("Link2", (0.0, 0.0, 0.0), (-0.28, 0.0, 0.0), 0.05),
    ("Link3", (0.0, 0.0, -0.01), (0.0, 0.0, 0.12), 0.048),
    ("Link3", (0.0, 0.0, 0.1175), (-0.225, 0.0, 0.1175), 0.045),
    ("Link4", (0.0, 0.0, 0.0), (0.0, -0.12, 0.0), 0.042),
    ("Link5", (0.0, 0.0, 0.0), (0.0, 0.088, 0.0), 0.042),
    ("Link6", (0.0, 0.0, -0.02), (0.0, 0.0, 0.0), 0.04),
)


@dataclass(frozen=True)
class IKConfig:
    """Damped-least-squares IK settings. Tolerances decide `reachable`; the solver aims far tighter."""

    pos_tol_m: float = 1e-3
    rot_tol_rad: float = 0.01
    max_iters: int = 200
    damping: float = 1e-2
    max_step_rad: float = 0.4  # per iteration, largest joint change
    converge_pos_m: float = 1e-7
    converge_rot_rad: float = 1e-6
    restarts: int = 6  # extra seeds near q_seed tried when the seeded solve fails
    restart_spread_rad: float = 0.8
    seed: int = 0
    max_joint_step_rad: float = 0.35  # ik_path: largest change of any joint between waypoints


@dataclass(frozen=True, eq=False)
class IKResult:
    """One IK solve. `q` (6,) is the best configuration found, inside the joint limits."""

    q: np.ndarray
    reachable: bool
    pos_err_m: float
    rot_err_rad: float
    iterations: int
    reason: str = ""


@dataclass(frozen=True, eq=False)
class IKPath:
    """IK along a pose sequence: q (N, 6), reachable (N,), pos_err_m (N,), rot_err_rad (N,), reasons (N)."""

    q: np.ndarray
    reachable: np.ndarray
    pos_err_m: np.ndarray
    rot_err_rad: np.ndarray
    reasons: list[str]

    @property
    def first_failure(self) -> int | None:
        """Index of the first unreachable waypoint, None when all are reachable."""
        bad = np.flatnonzero(~self.reachable)
        return int(bad[0]) if len(bad) else None

    @staticmethod
    def concatenate(paths: list["IKPath"]) -> "IKPath":
        """One IKPath from several, waypoints in order."""
        if not paths:
            z = np.zeros(0)
            return IKPath(np.zeros((0, 6)), np.zeros(0, bool), z, z.copy(), [])
        return IKPath(
            np.concatenate([p.q for p in paths]),
            np.concatenate([p.reachable for p in paths]),
            np.concatenate([p.pos_err_m for p in paths]),
            np.concatenate([p.rot_err_rad for p in paths]),
            [r for p in paths for r in p.reasons],
        )


def _check_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (6,):
        raise ValueError(f"Joint vector should have shape (6,), got {q.shape}.")
    return q


def _check_limits(q_min, q_max) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = _check_q(q_min).copy(), _check_q(q_max).copy()
    for j, name in enumerate(JOINT_NAMES):
        if not (Q_MIN[j] - 1e-9 <= lo[j] < hi[j] <= Q_MAX[j] + 1e-9):
            raise ValueError(f"joint limits of {name}: expected {np.rad2deg(Q_MIN[j]):.0f} <= min < max <= "
                             f"{np.rad2deg(Q_MAX[j]):.0f} deg, got [{np.rad2deg(lo[j]):.1f}, {np.rad2deg(hi[j]):.1f}]")
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi


def _check_T(T, name: str = "T_base_tcp") -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} should have shape (4, 4), got {T.shape}.")
    return T


def dh_fk_flange(q) -> np.ndarray:
    """base -> flange from the standard DH table, pure numpy (an independent check of the URDF)."""
    q = _check_q(q)
    T = np.eye(4)
    for (a, alpha, d, offset), qi in zip(DH_TABLE, q):
        th = qi + offset
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(alpha), np.sin(alpha)
        A = np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])
        T = T @ A
    return T


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation vector (base frame) taking R to R_target."""
    return pin.log3(R_target @ R.T)


class Nova2Model:
    """The Nova 2 arm with a tool. Build once; every method is cheap and takes numpy arrays."""

    def __init__(self, T_flange_tcp: np.ndarray | None = None, ik_config: IKConfig | None = None,
                 q_min=None, q_max=None):
        """Args:
        T_flange_tcp: (4, 4) tool transform; default `tool_transform()` (0.166 m along flange z).
        ik_config: IK settings; default `IKConfig()`.
        q_min, q_max: (6,) rad joint limits IK keeps to; default Q_MIN, Q_MAX. They may only narrow
            the arm's limits (a robot config's joint limits, `pipeline.robot.setup`).
        """
        self.T_flange_tcp = _check_T(tool_transform() if T_flange_tcp is None else T_flange_tcp, "T_flange_tcp")
        self.ik_config = ik_config or IKConfig()
        self.q_min, self.q_max = _check_limits(Q_MIN if q_min is None else q_min, Q_MAX if q_max is None else q_max)
        self._model = pin.buildModelFromUrdf(str(URDF_PATH))
        names = tuple(self._model.names[1:])
        if names != JOINT_NAMES:
            raise ValueError(f"{URDF_PATH}: joints should be {JOINT_NAMES}, got {names}.")
        flange = self._model.getFrameId("Link6")
        self._tcp_id = self._model.addFrame(
            pin.Frame("tcp", self._model.frames[flange].parentJoint, flange,
                      self._model.frames[flange].placement * pin.SE3(self.T_flange_tcp), pin.FrameType.OP_FRAME)
        )
        self._data = self._model.createData()
        self._link_ids = {n: self._model.getFrameId(n) for n in LINK_NAMES}
        self._flange_id = flange

    # Forward kinematics -----------------------------------------------------------------------------

    def _fk_frames(self, q: np.ndarray) -> None:
        pin.framesForwardKinematics(self._model, self._data, q)

    def fk_flange(self, q) -> np.ndarray:
        """T_base_flange (4, 4): base_link -> Link6."""
        self._fk_frames(_check_q(q))
        return self._data.oMf[self._flange_id].homogeneous.copy()

    def fk(self, q) -> np.ndarray:
        """T_base_tcp (4, 4) = fk_flange(q) @ T_flange_tcp."""
        self._fk_frames(_check_q(q))
        return self._data.oMf[self._tcp_id].homogeneous.copy()

    def fk_batch(self, qs) -> np.ndarray:
        """T_base_tcp for each row of qs (N, 6) -> (N, 4, 4)."""
        qs = np.asarray(qs, dtype=np.float64).reshape(-1, 6)
        return np.stack([self.fk(q) for q in qs]) if len(qs) else np.zeros((0, 4, 4))

    def link_poses(self, q) -> dict[str, np.ndarray]:
        """T_base_link (4, 4) of base_link, Link1..Link6 and "tcp", for drawing and checks."""
        self._fk_frames(_check_q(q))
        out = {n: self._data.oMf[i].homogeneous.copy() for n, i in self._link_ids.items()}
        out["tcp"] = self._data.oMf[self._tcp_id].homogeneous.copy()
        return out

    def collision_capsules(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """The arm's collision capsules at q: p0 (C, 3), p1 (C, 3) in the base frame, radii (C,), link names."""
        poses = self.link_poses(q)
        p0 = np.array([poses[n][:3, :3] @ a + poses[n][:3, 3] for n, a, _, _ in LINK_CAPSULES])
        p1 = np.array([poses[n][:3, :3] @ b + poses[n][:3, 3] for n, _, b, _ in LINK_CAPSULES])
        return p0, p1, np.array([c[3] for c in LINK_CAPSULES]), [c[0] for c in LINK_CAPSULES]

    def jacobian(self, q) -> np.ndarray:
        """(6, 6) TCP Jacobian in the base frame: rows (v, omega) of the TCP point, columns joints."""
        q = _check_q(q)
        return pin.computeFrameJacobian(self._model, self._data, q, self._tcp_id, pin.LOCAL_WORLD_ALIGNED).copy()

    # Inverse kinematics -----------------------------------------------------------------------------

    def reach_reason(self, T_base_tcp: np.ndarray) -> str:
        """Why the TCP target is certainly out of reach ("" when it may be reachable)."""
        p_flange = (_check_T(T_base_tcp) @ np.linalg.inv(self.T_flange_tcp))[:3, 3]
        dist = float(np.linalg.norm(p_flange - np.array([0.0, 0.0, SHOULDER_Z_M])))
        if dist > MAX_FLANGE_DIST_M + 1e-6:
            return (f"the flange target is {dist:.3f} m from the shoulder; reach is {REACH_M:.3f} m "
                    f"(at most {MAX_FLANGE_DIST_M:.3f} m to the flange with the wrist offsets)")
        return ""

    def _solve(self, T_target: np.ndarray, q0: np.ndarray, cfg: IKConfig) -> tuple[np.ndarray, float, float, int]:
        """DLS iterations from q0; returns (q, pos_err, rot_err, iterations)."""
        q = np.clip(q0, self.q_min, self.q_max)
        p_t, R_t = T_target[:3, 3], T_target[:3, :3]
        lam2 = cfg.damping**2
        m, d, fid = self._model, self._data, self._tcp_id
        for it in range(cfg.max_iters + 1):
            J = pin.computeFrameJacobian(m, d, q, fid, pin.LOCAL_WORLD_ALIGNED)
            pin.updateFramePlacement(m, d, fid)
            oMf = d.oMf[fid]
            e = np.concatenate([p_t - oMf.translation, rotation_error(R_t, oMf.rotation)])
            pe, re = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if (pe <= cfg.converge_pos_m and re <= cfg.converge_rot_rad) or it == cfg.max_iters:
                return q, pe, re, it
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            step = np.max(np.abs(dq))
            if step > cfg.max_step_rad:
                dq *= cfg.max_step_rad / step
            q = np.clip(q + dq, self.q_min, self.q_max)
        raise AssertionError("unreachable")  # the loop always returns

    def ik(self, T_base_tcp, q_seed, config: IKConfig | None = None, restarts: int | None = None) -> IKResult:
        """Solve for a TCP pose from q_seed (damped least squares, clamped to the joint limits).

        Never raises for an unreachable target: the result says `reachable=False` and why. When the
        seeded solve fails, `restarts` seeds near q_seed (seeded rng) are tried and the reachable
        solution closest to q_seed is kept.
        """
        cfg = config or self.ik_config
        T = _check_T(T_base_tcp)
        q_seed = _check_q(q_seed)
        n_restarts = cfg.restarts if restarts is None else restarts
        far = self.reach_reason(T)
        if far:
            q, pe, re, it = self._solve(T, q_seed, cfg)
            return IKResult(q, False, pe, re, it, far)
        best = self._solve(T, q_seed, cfg)
        total = best[3]
        ok = lambda r: r[1] <= cfg.pos_tol_m and r[2] <= cfg.rot_tol_rad  # noqa: E731
        if not ok(best) and n_restarts > 0:
            rng = np.random.default_rng(cfg.seed)
            found = []
            for _ in range(n_restarts):
                r = self._solve(T, q_seed + rng.uniform(-1, 1, 6) * cfg.restart_spread_rad, cfg)
                total += r[3]
                if ok(r):
                    found.append(r)
                elif r[1] + r[2] < best[1] + best[2]:
                    best = r
            if found:
                best = min(found, key=lambda r: float(np.max(np.abs(r[0] - q_seed))))
        q, pe, re, _ = best
        if ok(best):
            return IKResult(q, True, pe, re, total, "")
        at_limit = [JOINT_NAMES[j] for j in range(6) if q[j] <= self.q_min[j] + 1e-6 or q[j] >= self.q_max[j] - 1e-6]
        why = f"IK did not converge: {pe * 1000:.1f} mm and {re:.3f} rad from the target after {total} iterations"
        if at_limit:
            why += f" ({', '.join(at_limit)} at its limit)"
        elif abs(q[2]) < 0.02:
            why += f" (elbow fully stretched, joint3 at {q[2]:.3f} rad: the wrist centre is out of reach)"
        else:
            why += " (this position and orientation are out of reach from the seed)"
        return IKResult(q, False, pe, re, total, why)

    def ik_path(self, T_seq, q_seed, config: IKConfig | None = None) -> IKPath:
        """IK along (N, 4, 4) TCP poses, each solve seeded with the previous solution.

        A waypoint whose solution moves any joint more than `max_joint_step_rad` from the previous
        waypoint's (or, for the first, from q_seed) is flagged unreachable: a branch flip.
        """
        cfg = config or self.ik_config
        T_seq = np.asarray(T_seq, dtype=np.float64)
        if T_seq.ndim != 3 or T_seq.shape[1:] != (4, 4):
            raise ValueError(f"T_seq should have shape (N, 4, 4), got {T_seq.shape}.")
        N = len(T_seq)
        qs, ok = np.zeros((N, 6)), np.zeros(N, dtype=bool)
        pe, re, reasons = np.zeros(N), np.zeros(N), []
        q_prev = _check_q(q_seed).copy()
        for i, T in enumerate(T_seq):
            r = self.ik(T, q_prev, cfg, restarts=0)
            reason, reach = r.reason, r.reachable
            jump = np.abs(r.q - q_prev)
            j = int(np.argmax(jump))
            if reach and jump[j] > cfg.max_joint_step_rad:
                reach = False
                reason = (f"branch flip: {JOINT_NAMES[j]} jumps {jump[j]:.3f} rad from waypoint {i - 1} "
                          f"(limit {cfg.max_joint_step_rad:.3f} rad)" if i else
                          f"branch flip: {JOINT_NAMES[j]} jumps {jump[j]:.3f} rad from the seed "
                          f"(limit {cfg.max_joint_step_rad:.3f} rad)")
            qs[i], ok[i], pe[i], re[i] = r.q, reach, r.pos_err_m, r.rot_err_rad
            reasons.append(reason)
            q_prev = r.q
        return IKPath(qs, ok, pe, re, reasons)
