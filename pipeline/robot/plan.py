"""Planning and pre-flight of one trial on the Nova 2 (no networking).

`build_program` turns a grasp and the gripper trajectory xi* into segments (approach, descend, close,
follow, open, retreat); `plan` solves IK for every waypoint and time-parametrises the joint path with
TOPP-RA (`timing.py`), sampled at the ServoJ period, within the joint velocity and acceleration limits
and the TCP speed limit; `preflight` checks a plan before anything is dispatched. A refusal is a failed
`Check`, never an exception.

Frames: targets and the point cloud are in the world frame; `T_world_base` places the robot (identity
when the world frame is the robot base). TCP z is the approach axis. SI units (m, rad, s).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from pipeline.core.config import SERVO_PERIOD_S, TCP_SPEED_MAX_M_S
from pipeline.robot.model import JOINT_NAMES, Q_MAX, Q_MIN, QD_MAX, IKPath, Nova2Model
from pipeline.robot.timing import (Hold, Limits, Move, densify, joint_line, parametrise, spline_knots,
                                   stream_kinematics)

SEGMENT_NAMES = ("approach", "descend", "close", "follow", "open", "retreat")


@dataclass(frozen=True)
class PlanConfig:
    """Limits and geometry of a trial plan; conservative defaults."""

    approach_height_m: float = 0.10  # pre-grasp sits this far back along the grasp's -z (approach) axis
    retreat_height_m: float = 0.10  # retreat this far back along the last pose's -z axis
    joint_speed_frac: float = 0.5  # of QD_MAX
    # Of QD_MAX per second (rad/s^2): the notes give no acceleration figure, so the plan reaches its
    # speed limit in no less than joint_speed_frac / joint_accel_frac = 1 s.
    joint_accel_frac: float = 0.5
    tcp_speed_max_m_s: float = TCP_SPEED_MAX_M_S
    servo_period_s: float = SERVO_PERIOD_S
    table_z_m: float = 0.0
    table_margin_m: float = 0.01
    workspace_min_m: tuple[float, float, float] = (-0.7, -0.7, 0.0)
    workspace_max_m: tuple[float, float, float] = (0.7, 0.7, 0.9)
    max_joint_jump_rad: float = 0.35  # between IK waypoints, before time parametrisation
    start_tolerance_rad: float = 0.05  # first sample vs the robot's current joints
    collision_clearance_m: float = 0.01
    cart_step_m: float = 0.005  # straight lines are densified to steps no longer than this
    cart_rot_step_rad: float = 0.05  # ... and rotations no larger than this
    joint_step_rad: float = 0.02  # joint moves are densified to steps no larger than this
    knot_step_m: float = 0.02  # the timed path is a spline through the IK at each target and points this far apart
    knot_rot_step_rad: float = 0.2  # ... or this far apart in rotation
    gripper_dwell_s: float = 0.5  # hold still this long for each gripper action
    # Gripper box in the TCP frame (the embedded tabletop's parallel gripper, wrist to fingertips).
    gripper_half_extents_m: tuple[float, float, float] = (0.06, 0.025, 0.086)
    gripper_center_tcp_m: tuple[float, float, float] = (0.0, 0.0, -0.08)

    @property
    def joint_speed_limits(self) -> np.ndarray:
        """(6,) rad/s used by the plan."""
        return self.joint_speed_frac * QD_MAX

    @property
    def joint_accel_limits(self) -> np.ndarray:
        """(6,) rad/s^2 used by the plan."""
        return self.joint_accel_frac * QD_MAX

    @property
    def kinematic_limits(self) -> Limits:
        """The plan's joint velocity and acceleration limits and its TCP speed limit."""
        return Limits(self.joint_speed_limits, self.joint_accel_limits, self.tcp_speed_max_m_s)


@dataclass(frozen=True, eq=False)
class Segment:
    """One part of a trial. T_world_tcp (N, 4, 4): motion targets; for a gripper action, the pose it acts at."""

    name: str
    kind: str  # "joint" | "cartesian" | "gripper"
    T_world_tcp: np.ndarray
    gripper: int | None = None  # ToolDO(1, value) for kind "gripper"


@dataclass(frozen=True, eq=False)
class Plan:
    """A time-parametrised trial.

    t (K,) s at the servo period; q (K, 6) rad; T_world_tcp (K, 4, 4); segment (K,) index into
    segment_names; gripper_events ((sample, value), ...) where the ToolDO is sent before the hold;
    ik the per-waypoint IK report (W waypoints), ik_segment (W,) and ik_T_world_tcp (W, 4, 4) targets.
    """

    t: np.ndarray
    q: np.ndarray
    T_world_tcp: np.ndarray
    segment: np.ndarray
    segment_names: tuple[str, ...]
    gripper_events: tuple[tuple[int, int], ...]
    ik: IKPath
    ik_segment: np.ndarray
    ik_T_world_tcp: np.ndarray
    T_world_base: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def duration_s(self) -> float:
        """Time of the last sample."""
        return float(self.t[-1]) if len(self.t) else 0.0


@dataclass(frozen=True)
class Check:
    """One pre-flight check. `waypoint` is the first failing sample (the IK waypoint for "ik")."""

    name: str
    ok: bool
    detail: str
    waypoint: int | None = None


@dataclass(frozen=True)
class Preflight:
    """Every pre-flight check; dispatch only when `ok`."""

    checks: tuple[Check, ...]

    @property
    def ok(self) -> bool:
        """Whether every check passed."""
        return all(c.ok for c in self.checks)

    @property
    def failures(self) -> tuple[Check, ...]:
        """The checks that failed, in order."""
        return tuple(c for c in self.checks if not c.ok)

    def by_name(self, name: str) -> Check:
        """The check called `name`."""
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(f"no pre-flight check named {name!r}; have {[c.name for c in self.checks]}")


# Program ------------------------------------------------------------------------------------------


def _offset_along_z(T: np.ndarray, dz: float) -> np.ndarray:
    """T moved by dz along its own z axis."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + dz * T[:3, 2]
    return out


def build_program(T_world_grasp, T_world_ee_traj, config: PlanConfig = PlanConfig()) -> list[Segment]:
    """The whole trial as segments: approach, descend, close, follow, open, retreat.

    Args:
        T_world_grasp: (4, 4) grasp TCP pose (z = approach axis).
        T_world_ee_traj: (T, 4, 4) TCP poses to follow while holding the object (xi*).
    """
    T_grasp = np.asarray(T_world_grasp, dtype=np.float64)
    traj = np.asarray(T_world_ee_traj, dtype=np.float64)
    if T_grasp.shape != (4, 4):
        raise ValueError(f"T_world_grasp should have shape (4, 4), got {T_grasp.shape}.")
    if traj.ndim != 3 or traj.shape[1:] != (4, 4) or len(traj) < 1:
        raise ValueError(f"T_world_ee_traj should have shape (T, 4, 4) with T >= 1, got {traj.shape}.")
    T_pre = _offset_along_z(T_grasp, -config.approach_height_m)
    T_up = _offset_along_z(traj[-1], -config.retreat_height_m)
    return [
        Segment("approach", "joint", T_pre[None]),
        Segment("descend", "cartesian", np.stack([T_pre, T_grasp])),
        Segment("close", "gripper", T_grasp[None], 1),
        Segment("follow", "cartesian", traj.copy()),
        Segment("open", "gripper", traj[-1][None], 0),
        Segment("retreat", "cartesian", np.stack([traj[-1], T_up])),
    ]


# Plan ---------------------------------------------------------------------------------------------

def plan(program: list[Segment], model: Nova2Model, q_current, config: PlanConfig = PlanConfig(),
         T_world_base: np.ndarray | None = None) -> Plan:
    """Solve IK for the program from q_current and time-parametrise it at the servo period.

    Unreachable waypoints do not raise: the plan still comes back and its `ik` report says which
    waypoint failed and why (pre-flight refuses it).
    """
    T_world_base = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
    T_base_world = np.linalg.inv(T_world_base)
    q = np.asarray(q_current, dtype=np.float64).reshape(6).copy()
    ik_cfg = dataclasses.replace(model.ik_config, max_joint_step_rad=config.max_joint_jump_rad)
    items: list[Move | Hold] = []
    iks, ik_seg, ik_T, events = [], [], [], []  # events: (timeline item, ToolDO value)
    for si, seg in enumerate(program):
        if seg.kind == "gripper":
            events.append((len(items), int(seg.gripper)))
            items.append(Hold(q.copy(), si, config.gripper_dwell_s))
            continue
        q_from = q.copy()
        if seg.kind == "joint":
            targets, qs = seg.T_world_tcp, []
            for T in targets:
                r = model.ik(T_base_world @ T, q, ik_cfg)
                iks.append(IKPath(r.q[None], np.array([r.reachable]), np.array([r.pos_err_m]),
                                  np.array([r.rot_err_rad]), [r.reason]))
                qs.append(joint_line(q, r.q, config.joint_step_rad))
                q = r.q
            qs = np.concatenate(qs)
        elif seg.kind == "cartesian":
            start = T_world_base @ model.fk(q)
            targets = densify(np.concatenate([start[None], seg.T_world_tcp]), config.cart_step_m,
                              config.cart_rot_step_rad)[1:]
            if len(targets) == 0:
                continue
            path = model.ik_path(T_base_world @ targets, q, ik_cfg)
            iks.append(path)
            chain = np.concatenate([start[None], targets])
            pinned = np.array([np.any(np.all(np.abs(seg.T_world_tcp - T) < 1e-9, axis=(1, 2))) for T in chain])
            knots = spline_knots(chain, pinned, config.knot_step_m, config.knot_rot_step_rad)
            qs = path.q[knots[1:] - 1]
        else:
            raise ValueError(f"segment {seg.name!r}: kind should be joint, cartesian or gripper, got {seg.kind!r}.")
        items.append(Move(np.concatenate([q_from[None], qs]), si))
        q = qs[-1].copy()
        ik_seg += [si] * len(targets)
        ik_T.append(np.asarray(targets))
    if items:
        timed = parametrise(model, items, config.kinematic_limits, config.servo_period_s)
        t, q_s, segment = timed.t, timed.q, timed.segment
        gripper_events = tuple((int(np.searchsorted(t, timed.starts[i] - 1e-9)), v) for i, v in events)
    else:  # nothing moves: one sample at the start
        t, q_s, segment, gripper_events = np.zeros(1), q[None].copy(), np.zeros(1, dtype=int), ()
    return Plan(t=t, q=q_s, T_world_tcp=T_world_base @ model.fk_batch(q_s), segment=segment,
                segment_names=tuple(sg.name for sg in program), gripper_events=gripper_events,
                ik=IKPath.concatenate(iks), ik_segment=np.asarray(ik_seg, dtype=int),
                ik_T_world_tcp=np.concatenate(ik_T) if ik_T else np.zeros((0, 4, 4)), T_world_base=T_world_base)


# Pre-flight ---------------------------------------------------------------------------------------

MOVING_LINKS = ("Link1", "Link2", "Link3", "Link4", "Link5", "Link6", "tcp")  # origins the workspace checks watch


def _where(plan: Plan, k: int) -> str:
    """'sample k (t = ..., segment ...)' for failure details."""
    seg = plan.segment_names[plan.segment[k]] if len(plan.segment) > k and plan.segment_names else "?"
    return f"sample {k} (t = {plan.t[k]:.2f} s, segment '{seg}')"


def _xyz(p) -> str:
    return f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m"


def _check_ik(plan: Plan) -> Check:
    ik, n = plan.ik, len(plan.ik.reachable)
    i = ik.first_failure
    if i is None:
        worst = (ik.pos_err_m.max() * 1000, ik.rot_err_rad.max()) if n else (0.0, 0.0)
        return Check("ik", True, f"all {n} waypoints reachable (worst error {worst[0]:.3f} mm, {worst[1]:.4f} rad).")
    seg = plan.segment_names[plan.ik_segment[i]]
    n_bad = int((~ik.reachable).sum())
    return Check("ik", False, f"waypoint {i} of {n} (segment '{seg}', TCP at {_xyz(plan.ik_T_world_tcp[i][:3, 3])}) "
                              f"is unreachable: {ik.reasons[i]}; {n_bad} waypoints fail in all.", i)


def _check_joint_limits(plan: Plan) -> Check:
    over = np.maximum(plan.q - Q_MAX, Q_MIN - plan.q)
    bad = np.argwhere(over > 1e-9)
    if len(bad) == 0:
        return Check("joint-limits", True, f"all {len(plan.q)} samples inside the joint limits.")
    k, j = bad[0]
    lim = Q_MAX[j] if plan.q[k, j] > 0 else Q_MIN[j]
    return Check("joint-limits", False, f"{_where(plan, k)}: {JOINT_NAMES[j]} at {plan.q[k, j]:.3f} rad is beyond "
                                        f"its limit {lim:.3f} rad.", int(k))


def _check_box(plan: Plan, points: np.ndarray, config: PlanConfig) -> Check:
    lo, hi = np.asarray(config.workspace_min_m), np.asarray(config.workspace_max_m)
    out = np.any((points < lo - 1e-9) | (points > hi + 1e-9), axis=2)  # (K, L)
    bad = np.argwhere(out)
    box = ", ".join(f"{a} [{lo[i]:.2f}, {hi[i]:.2f}]" for i, a in enumerate("xyz"))
    if len(bad) == 0:
        return Check("workspace", True, f"TCP and link origins stay inside the box {box} m.")
    k, li = bad[0]
    return Check("workspace", False, f"{_where(plan, k)}: {MOVING_LINKS[li]} at {_xyz(points[k, li])} is outside the "
                                     f"workspace box {box} m ({int(out.any(1).sum())} samples outside).", int(k))


def _check_table(plan: Plan, points: np.ndarray, config: PlanConfig) -> Check:
    z_min = config.table_z_m + config.table_margin_m
    bad = np.argwhere(points[:, :, 2] < z_min - 1e-9)
    if len(bad) == 0:
        return Check("table", True, f"TCP and link origins stay above z = {z_min:.3f} m (lowest "
                                    f"{points[:, :, 2].min():.3f} m).")
    k, li = bad[0]
    return Check("table", False, f"{_where(plan, k)}: {MOVING_LINKS[li]} at z = {points[k, li, 2]:.3f} m is below the "
                                 f"table plus margin, z = {z_min:.3f} m.", int(k))


def _check_rate(plan: Plan, name: str, rate: np.ndarray, limits: np.ndarray, unit: str, labels, per_step: bool) -> Check:
    """rate (N, J) absolute, per step k -> k + 1 (`per_step`, a speed) or per sample k; limits (J,)."""
    ratio = rate / limits
    bad = (ratio > 1 + 1e-9).any(1) if ratio.size else np.zeros(0, dtype=bool)
    if not bad.any():
        return Check(name, True, f"peak {name} is {float(ratio.max()) if ratio.size else 0.0:.3f} of the limit.")
    k = int(np.argmax(bad))
    j = int(np.argmax(ratio[k] > 1 + 1e-9))
    at, verb, many = (f"{_where(plan, k)} -> {k + 1}", "moves", "steps too fast") if per_step else \
        (_where(plan, k), "accelerates", "samples too abrupt, the arm at rest before and after the plan")
    return Check(name, False, f"{at}: {labels[j]} {verb} at {rate[k, j]:.3f} {unit}, limit {limits[j]:.3f} {unit} "
                              f"({int(bad.sum())} {many}).", k)


def _check_speed(plan: Plan, name: str, steps: np.ndarray, limits: np.ndarray, unit: str, labels) -> Check:
    """steps (K-1, J) absolute displacements; limits (J,) per second."""
    dt = np.diff(plan.t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        return Check(name, False, f"time does not increase from sample {k} to {k + 1} "
                                  f"({plan.t[k]:.4f} s -> {plan.t[k + 1]:.4f} s).", k)
    return _check_rate(plan, name, steps / dt[:, None], limits, unit, labels, per_step=True)


def _check_acceleration(plan: Plan, config: PlanConfig) -> Check:
    """(v_out - v_in) / period at every sample, the arm at rest before the first and after the last (at the
    servo period: the timing check refuses other spacings)."""
    qdd = np.abs(stream_kinematics(plan.q, config.servo_period_s).qdd[1:-1])  # (K, 6): row k is sample k
    return _check_rate(plan, "joint-acceleration", qdd, config.joint_accel_limits, "rad/s^2", JOINT_NAMES,
                       per_step=False)


def _check_jumps(plan: Plan, config: PlanConfig) -> Check:
    limit = min(config.max_joint_jump_rad, float(QD_MAX.min()) * config.servo_period_s)
    d = np.abs(np.diff(plan.q, axis=0))
    bad = np.argwhere(d > limit * (1 + 1e-9))
    if len(bad) == 0:
        peak = float(d.max()) if d.size else 0.0
        return Check("jumps", True, f"largest step between samples is {peak:.4f} rad (limit {limit:.4f} rad).")
    k, j = bad[0]
    return Check("jumps", False, f"{_where(plan, k)} -> {k + 1}: {JOINT_NAMES[j]} jumps {d[k, j]:.3f} rad, more than the "
                                 f"{limit:.4f} rad the arm can move in one {config.servo_period_s:.3f} s servo period.",
                 int(k))


def _check_start(plan: Plan, q_current: np.ndarray, config: PlanConfig) -> Check:
    d = np.abs(plan.q[0] - q_current)
    j = int(np.argmax(d))
    if d[j] <= config.start_tolerance_rad:
        return Check("start", True, f"first sample within {d[j]:.4f} rad of the current joints.")
    return Check("start", False, f"sample 0: {JOINT_NAMES[j]} is {d[j]:.3f} rad from the robot's current "
                                 f"{q_current[j]:.3f} rad (tolerance {config.start_tolerance_rad:.3f} rad).", 0)


def _segment_distance(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points P (n, 3) from the segment a-b."""
    ab = b - a
    s = np.clip((P - a) @ ab / max(float(ab @ ab), 1e-18), 0.0, 1.0)
    return np.linalg.norm(P - (a + s[:, None] * ab), axis=1)


def _check_collision(plan: Plan, model: Nova2Model, config: PlanConfig, cloud: np.ndarray | None,
                     grasped: np.ndarray | None) -> Check:
    if cloud is None or len(cloud) == 0:
        return Check("collision", True, "no point cloud given: nothing to collide with.")
    keep = ~grasped if grasped is not None else np.ones(len(cloud), dtype=bool)
    P = cloud[keep]
    if len(P) == 0:
        return Check("collision", True, "only the grasped object's points were given (exempt).")
    tree, c = cKDTree(P), config.collision_clearance_m
    R_wb, p_wb = plan.T_world_base[:3, :3], plan.T_world_base[:3, 3]
    half = np.asarray(config.gripper_half_extents_m)
    hits = []  # (sample, part, clearance, point)
    for k, q in enumerate(plan.q):
        p0, p1, radii, names = model.collision_capsules(q)
        p0, p1 = p0 @ R_wb.T + p_wb, p1 @ R_wb.T + p_wb
        mid, reach = (p0 + p1) / 2, np.linalg.norm(p1 - p0, axis=1) / 2 + radii + c
        for ci, idx in enumerate(tree.query_ball_point(mid, reach)):
            if idx:
                d = _segment_distance(P[idx], p0[ci], p1[ci]) - radii[ci]
                m = int(np.argmin(d))
                if d[m] < c:
                    hits.append((k, names[ci], float(d[m]), P[idx[m]]))
        T = plan.T_world_tcp[k]
        centre = T[:3, :3] @ np.asarray(config.gripper_center_tcp_m) + T[:3, 3]
        idx = tree.query_ball_point(centre, float(np.linalg.norm(half)) + c)
        if idx:
            local = (P[idx] - centre) @ T[:3, :3]
            d = np.linalg.norm(np.maximum(np.abs(local) - half, 0.0), axis=1)
            m = int(np.argmin(d))
            if d[m] < c:
                hits.append((k, "gripper", float(d[m]), P[idx[m]]))
    n_exempt = int(len(cloud) - len(P))
    if not hits:
        return Check("collision", True, f"arm and gripper keep {c:.3f} m from all {len(P)} cloud points "
                                        f"({n_exempt} grasped-object points exempt).")
    k, part, d, p = hits[0]
    n_samples = len({h[0] for h in hits})
    return Check("collision", False, f"{_where(plan, k)}: {part} is {d:.3f} m from a cloud point at {_xyz(p)}, "
                                     f"clearance is {c:.3f} m ({n_samples} samples collide).", k)


def preflight(plan: Plan, model: Nova2Model, config: PlanConfig, q_current, cloud_world=None,
              grasped_mask=None, calibrated: bool = False) -> Preflight:
    """Check a plan before dispatch: ik, joint-limits, workspace, joint-speed, tcp-speed, joint-acceleration,
    timing, table, collision, jumps, start and calibration. Geometry is recomputed from plan.q (what is streamed).

    Args:
        cloud_world: (P, 3) scene points in the world frame, or None.
        grasped_mask: (P,) bool, True for the grasped object's points (exempt), or None.
        calibrated: whether the camera-to-robot transform comes from a real calibration.
    """
    q_current = np.asarray(q_current, dtype=np.float64).reshape(6)
    cloud = None if cloud_world is None else np.asarray(cloud_world, dtype=np.float64)
    if cloud is not None and (cloud.ndim != 2 or cloud.shape[1] != 3):
        raise ValueError(f"cloud_world should have shape (P, 3), got {cloud.shape}.")
    grasped = None if grasped_mask is None else np.asarray(grasped_mask, dtype=bool)
    if grasped is not None and (cloud is None or grasped.shape != (len(cloud),)):
        raise ValueError(f"grasped_mask should have shape (P,) matching cloud_world, got {grasped.shape}.")
    if len(plan.q) == 0:
        return Preflight((Check("samples", False, "the plan has no samples."),))
    T_wb = plan.T_world_base
    poses = [model.link_poses(q) for q in plan.q]
    points = np.array([[(T_wb @ ps[n])[:3, 3] for n in MOVING_LINKS] for ps in poses])  # (K, 7, 3)
    p_tcp = points[:, -1]
    period = config.servo_period_s
    uniform = np.allclose(np.diff(plan.t), period, rtol=0, atol=1e-9)
    checks = (
        _check_ik(plan),
        _check_joint_limits(plan),
        _check_box(plan, points, config),
        _check_speed(plan, "joint-speed", np.abs(np.diff(plan.q, axis=0)), config.joint_speed_limits, "rad/s",
                     JOINT_NAMES),
        _check_speed(plan, "tcp-speed", np.linalg.norm(np.diff(p_tcp, axis=0), axis=1)[:, None],
                     np.array([config.tcp_speed_max_m_s]), "m/s", ("the TCP",)),
        _check_acceleration(plan, config),
        Check("timing", bool(uniform), f"samples {'are' if uniform else 'are not'} spaced at the "
                                       f"{period:.3f} s servo period ({len(plan.t)} samples, {plan.duration_s:.2f} s)."),
        _check_table(plan, points, config),
        _check_collision(plan, model, config, cloud, grasped),
        _check_jumps(plan, config),
        _check_start(plan, q_current, config),
        Check("calibration", bool(calibrated),
              "camera-to-robot calibration present." if calibrated else
              "no real camera-to-robot calibration: a camera-framed session cannot be dispatched; "
              "calibrate the camera against the robot and load the result."),
    )
    return Preflight(checks)
