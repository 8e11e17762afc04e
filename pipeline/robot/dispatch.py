"""Dispatch of one trial to a Dobot Nova 2: prepare (everything decided before anything is sent), a dry
run for the viewer, the guarded ServoJ stream, and the Execution that closes the loop.

`prepare` builds the program, the time-parametrised plan and its pre-flight from a Trial. `Dispatcher.run`
sends it only when armed, when the pre-flight passed, when the robot's joints (read from the feedback
stream) are at the plan's start and when the stream it is about to send passes its own limit check;
otherwise it refuses and sends nothing. While streaming it watches every feedback packet and stops the
arm on a tracking deviation, a controller error, lost feedback or a lost dashboard link, or a stop
request. `execution_from_dispatch` turns the executed joint stream into the pipeline's `Execution`.

Gripper: the ToolDO of a gripper event is sent as `ToolDOInstant(1, v)` right after the ServoJ that
follows the event's sample, i.e. when the arm has just reached the grasp (or release) pose and holds
still for the dwell. The queued `ToolDO` would wait in the controller's motion queue behind the
buffered servo targets (and be dropped by a Stop), so its effective time would be unknown; the instant
form takes effect when it is sent, in stream order, and its send time is the recorded event time.

Frames and units: world = robot base unless `T_world_base` says otherwise; SI inside (m, rad, s),
degrees only at the wire (`DobotClient.servoj`).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from pipeline.robot.client import DobotClient, DobotConnectionError, DobotError, DobotTimeout
from pipeline.robot.model import JOINT_NAMES, Q_MAX, Q_MIN, Nova2Model
from pipeline.robot.plan import Plan, PlanConfig, Preflight, Segment, build_program, plan, preflight
from pipeline.robot.protocol import DobotProtocolError, RobotMode
from pipeline.types import Execution, Verdict

OUTCOMES = ("completed", "stopped", "deviation", "controller-error", "lost-connection", "refused")
TRACKING_WINDOW = 4  # commands: the arm may lag this many servo periods behind the stream (queue, latency)
SETTLE_TOL_RAD = 2e-3  # the arm has settled when idle (RobotMode 5) this close to the last command
CLOUD_VOXEL_M = 0.005  # the pre-flight collision cloud is thinned to one point per voxel
_MOVING_LINKS = ("Link1", "Link2", "Link3", "Link4", "Link5", "Link6", "tcp")
_POLL_S = 0.001


@dataclass(frozen=True)
class DispatchConfig:
    """Streaming and monitoring limits. `servo_period_s` is the one servo period: it overrides
    `plan.servo_period_s` (see `plan_config`)."""

    servo_period_s: float = 0.03
    max_tracking_error_rad: float = 0.08  # stop when |q_actual - q_sent| exceeds this on any joint
    feedback_timeout_s: float = 0.1  # stop when no feedback packet arrived for this long
    settle_timeout_s: float = 5.0
    plan: PlanConfig = PlanConfig()

    @property
    def plan_config(self) -> PlanConfig:
        """The PlanConfig used for planning and checks, at this config's servo period."""
        return dataclasses.replace(self.plan, servo_period_s=self.servo_period_s)


@dataclass(frozen=True, eq=False)
class Prepared:
    """Everything decided before anything is sent.

    program: the trial's segments; plan: K samples at the servo period; preflight: its checks;
    q_start (6,) rad: the robot joints the plan starts from; summary: what will be sent, in words.
    """

    program: list[Segment]
    plan: Plan
    preflight: Preflight
    q_start: np.ndarray
    summary: list[str]


@dataclass(frozen=True, eq=False)
class DispatchRecord:
    """What happened on the wire. Times are seconds since the first ServoJ was due; joints rad.

    t_sent (S,), q_sent (S, 6): every ServoJ that left the client; t_feedback (F,), q_feedback (F, 6),
    mode_feedback (F,): the feedback packets seen; tracking_error_rad (F,): per packet, the largest
    joint error against the nearest of the commands in force (the last TRACKING_WINDOW sent);
    gripper_events ((t, value), ...) ToolDOInstant(1, value) as sent; planned_t (K,), planned_q (K, 6).
    """

    outcome: str
    reason: str
    t_sent: np.ndarray
    q_sent: np.ndarray
    t_feedback: np.ndarray
    q_feedback: np.ndarray
    mode_feedback: np.ndarray
    tracking_error_rad: np.ndarray
    gripper_events: list[tuple[float, int]]
    planned_t: np.ndarray
    planned_q: np.ndarray

    @property
    def max_tracking_error_rad(self) -> float:
        return float(self.tracking_error_rad.max()) if len(self.tracking_error_rad) else 0.0

    def to_record(self) -> dict[str, Any]:
        """JSON-able values and numpy arrays, for `Execution.record`."""
        return {
            "outcome": self.outcome, "reason": self.reason,
            "t_sent": self.t_sent, "q_sent": self.q_sent,
            "t_feedback": self.t_feedback, "q_feedback": self.q_feedback, "mode_feedback": self.mode_feedback,
            "tracking_error_rad": self.tracking_error_rad,
            "max_tracking_error_rad": self.max_tracking_error_rad,
            "gripper_events": [[float(t), int(v)] for t, v in self.gripper_events],
            "planned_t": self.planned_t, "planned_q": self.planned_q,
            "n_sent": int(len(self.t_sent)), "n_feedback": int(len(self.t_feedback)),
        }


# Prepare ------------------------------------------------------------------------------------------


def _voxel_thin(P: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel."""
    if len(P) == 0:
        return np.zeros(0, dtype=int)
    _, idx = np.unique(np.floor(P / voxel).astype(np.int64), axis=0, return_index=True)
    return np.sort(idx)


def scene_cloud(observation, object_name: str) -> tuple[np.ndarray, np.ndarray]:
    """World points of the observation's valid depth (P, 3), thinned to CLOUD_VOXEL_M, and a (P,) mask
    of the grasped object's points (its instance mask), which the collision check exempts."""
    from pipeline.grasp import backproject_pixels

    depth, masks = np.asarray(observation.depth), np.asarray(observation.instance_masks)
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    P = backproject_pixels(np.stack([u, v], axis=1), depth[v, u], observation.camera)
    ids = [i for i, n in observation.instance_names.items() if n == object_name]
    grasped = np.isin(masks[v, u], ids)
    keep = np.concatenate([np.flatnonzero(~grasped)[_voxel_thin(P[~grasped], CLOUD_VOXEL_M)],
                           np.flatnonzero(grasped)[_voxel_thin(P[grasped], CLOUD_VOXEL_M)]])
    return P[keep], grasped[keep]


def _trial_trajectory(trial):
    """xi*: the optimize stage's trajectory, else the retargeted one."""
    opt = trial.outputs.get("optimize")
    if opt is not None:
        return opt.trajectory
    traj = trial.outputs.get("retarget")
    if traj is None:
        raise ValueError("prepare: the trial has no trajectory: run the retarget (and optimize) stage first.")
    return traj


def prepare(trial, model: Nova2Model, q_current, config: DispatchConfig = DispatchConfig(), *,
            calibrated: bool | None = None, T_world_base=None) -> Prepared:
    """Plan and pre-flight a Trial for dispatch from the robot's joints `q_current` (6,) rad.

    Uses the grasp, xi* (optimize output, else retarget) and the observation's depth back-projected into
    the world as the collision cloud (the grasped object's instance-mask points exempt).

    Args:
        calibrated: whether the camera-to-robot transform is a real calibration. Default: the embedded
            tabletop (`trial.world is not None`) is calibrated by construction; an imported scene is
            not, because a Trial does not say whether its observation is camera-framed (the session
            manifest's `camera_framed` does: see `emboalign_viz.dispatch_cli.session_calibrated`).
        T_world_base: (4, 4) robot base in the world; identity (world = robot base) by default.
    """
    grasp = trial.outputs.get("grasp")
    if grasp is None:
        raise ValueError("prepare: the trial has no grasp: run the grasp stage first.")
    traj = _trial_trajectory(trial)
    obs = trial.outputs.get("observation")
    cloud, grasped = (None, None) if obs is None else scene_cloud(obs, grasp.object_name)
    if calibrated is None:
        calibrated = trial.world is not None
    return prepare_poses(grasp.T_world_grasp, traj.T_world_ee, model, q_current, config, cloud_world=cloud,
                         grasped_mask=grasped, calibrated=calibrated, T_world_base=T_world_base)


def prepare_poses(T_world_grasp, T_world_ee, model: Nova2Model, q_current, config: DispatchConfig = DispatchConfig(),
                  *, cloud_world=None, grasped_mask=None, calibrated: bool = False, T_world_base=None) -> Prepared:
    """`prepare` from poses: grasp (4, 4) and xi* (T, 4, 4) TCP poses in the world frame."""
    q0 = np.asarray(q_current, dtype=np.float64).reshape(6).copy()
    pc = config.plan_config
    program = build_program(T_world_grasp, T_world_ee, pc)
    p = plan(program, model, q0, pc, T_world_base)
    pf = preflight(p, model, pc, q0, cloud_world, grasped_mask, calibrated=calibrated)
    return Prepared(program, p, pf, q0, _summary(p, pf, config))


def _summary(p: Plan, pf: Preflight, config: DispatchConfig) -> list[str]:
    period = config.servo_period_s
    lines = [f"ServoJ x {len(p.t)} over {p.duration_s:.2f} s at {period * 1000:.0f} ms (t={period:g})"]
    for k, v in p.gripper_events:
        seg = p.segment_names[p.segment[k]] if len(p.segment) > k else "?"
        lines.append(f"ToolDOInstant(1,{v}) at {p.t[min(k + 1, len(p.t) - 1)]:.2f} s (segment '{seg}')")
    lim = config.plan_config.joint_speed_limits
    if len(p.q) > 1:
        qd = np.abs(np.diff(p.q, axis=0)).max(axis=0) / period
        lines.append("peak joint speed " + ", ".join(f"{qd[j]:.2f}" for j in range(6)) +
                     f" rad/s (limit {lim[0]:.2f})")
    lines.append("start at joints (deg) " + ", ".join(f"{np.rad2deg(v):.1f}" for v in p.q[0]))
    lines.append("EnableRobot() first if the arm is disabled; Stop() on any deviation or error")
    lines.append("pre-flight OK" if pf.ok else
                 "pre-flight REFUSES: " + "; ".join(f"{c.name}: {c.detail}" for c in pf.failures))
    return lines


def dry_run_frames(prepared: Prepared, model: Nova2Model,
                   fps: float = 30.0) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """Frames for animating the plan: times (F,) at `fps` from 0 to the plan's end (the last frame is the
    last sample) and, per frame, T_world_link (4, 4) of base_link, Link1..Link6 and "tcp" (joints
    interpolated linearly between samples)."""
    if fps <= 0:
        raise ValueError(f"dry_run_frames: fps should be > 0, got {fps}.")
    p = prepared.plan
    n = int(np.floor(p.duration_s * fps + 1e-9)) + 1
    t = np.arange(n) / fps
    if t[-1] < p.duration_s - 1e-9:  # end on the last sample
        t = np.append(t, p.duration_s)
    T_wb = p.T_world_base
    frames = []
    for ti in t:
        q = np.array([np.interp(ti, p.t, p.q[:, j]) for j in range(6)])
        frames.append({name: T_wb @ T for name, T in model.link_poses(q).items()})
    return t, frames


# Dispatch -----------------------------------------------------------------------------------------


class _Abort(Exception):
    def __init__(self, outcome: str, reason: str):
        super().__init__(reason)
        self.outcome, self.reason = outcome, reason


def check_stream(stream: np.ndarray, model: Nova2Model, config: PlanConfig, T_world_base: np.ndarray) -> str:
    """Why the joint stream (S, 6) must not be sent ("" when it may): non-finite values, joint limits,
    joint speed between consecutive commands, workspace box and table for the TCP and link origins."""
    if not np.all(np.isfinite(stream)):
        return "the stream has non-finite joint values"
    over = np.argwhere((stream > Q_MAX + 1e-9) | (stream < Q_MIN - 1e-9))
    if len(over):
        k, j = over[0]
        return f"command {k}: {JOINT_NAMES[j]} at {stream[k, j]:.3f} rad is beyond its limit"
    if len(stream) > 1:
        ratio = np.abs(np.diff(stream, axis=0)) / (config.joint_speed_limits * config.servo_period_s)
        if ratio.max() > 1 + 1e-9:
            k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            return (f"command {k} -> {k + 1}: {JOINT_NAMES[j]} would move at {ratio[k, j]:.2f} x its speed limit "
                    f"({config.joint_speed_limits[j]:.3f} rad/s)")
    lo, hi = np.asarray(config.workspace_min_m), np.asarray(config.workspace_max_m)
    z_min = config.table_z_m + config.table_margin_m
    for k, q in enumerate(stream):
        poses = model.link_poses(q)
        for name in _MOVING_LINKS:
            p = (T_world_base @ poses[name])[:3, 3]
            if np.any(p < lo - 1e-9) or np.any(p > hi + 1e-9) or p[2] < z_min - 1e-9:
                return (f"command {k}: {name} at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m leaves the workspace box "
                        f"or goes below z = {z_min:.3f} m")
    return ""


def _lead_in(q_from: np.ndarray, q_to: np.ndarray, config: PlanConfig) -> np.ndarray:
    """Joint-linear commands from the actual joints to the plan's first sample, within the speed limit
    (M, 6), ending at q_to."""
    steps = np.abs(q_to - q_from) / (config.joint_speed_limits * config.servo_period_s)
    n = max(1, int(np.ceil(float(steps.max()) - 1e-9)))
    return q_from + (q_to - q_from) * (np.arange(1, n + 1) / n)[:, None]


class _Log:
    """Mutable buffers of one run (the record is built from them at the end)."""

    def __init__(self) -> None:
        self.t_sent: list[float] = []
        self.q_sent: list[np.ndarray] = []
        self.t_fb: list[float] = []
        self.q_fb: list[np.ndarray] = []
        self.mode_fb: list[int] = []
        self.err: list[float] = []
        self.events: list[tuple[float, int]] = []


class Dispatcher:
    """Streams a Prepared trial to a connected DobotClient and watches it. One run at a time.

    `stop` and `emergency_stop` may be called from any thread (the UI's buttons).
    """

    def __init__(self, client: DobotClient, model: Nova2Model, config: DispatchConfig = DispatchConfig(), *,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        """Args:
        client: a connected client (dashboard and feedback).
        model: the arm model the plan was made with (for the stream check).
        config: limits; `config.servo_period_s` is the streaming period.
        clock, sleep: the time source (tests of the stream logic pass a virtual clock).
        """
        self.client, self.model, self.config = client, model, config
        self._clock, self._sleep = clock, sleep
        self._lock = threading.Lock()  # held across (stop check + send) so nothing follows a Stop
        self._stop_requested = threading.Event()
        self._estop_requested = False
        self._cancel: threading.Event | None = None
        self._running = threading.Lock()

    # -- operator --------------------------------------------------------------------------------

    def stop(self) -> None:
        """Stop the arm now (Stop()); the running dispatch ends with outcome "stopped". Never raises: with
        the dashboard link down the controller halts by itself and the run reports lost-connection."""
        with self._lock:
            self._stop_requested.set()
            try:
                self.client.stop()
            except Exception:  # the run loop reports the link state; a stop must never raise at the UI
                pass

    def emergency_stop(self) -> None:
        """Press the software emergency stop (EmergencyStop(1)); the running dispatch ends "stopped".

        Unlike `stop`, this raises when the command cannot reach the controller (the operator must
        know). It does not wait for the stream's lock. Release with client.emergency_stop(False),
        client.clear_error(), client.enable()."""
        self._estop_requested = True
        self._stop_requested.set()
        self.client.emergency_stop(True)

    # -- run -------------------------------------------------------------------------------------

    def run(self, prepared: Prepared, *, armed: bool, on_progress: Callable[[float, str], None] | None = None,
            cancel: threading.Event | None = None) -> DispatchRecord:
        """Send the prepared trial and watch it; never raises for controller or link trouble.

        Refuses (outcome "refused", nothing sent) unless `armed`, the pre-flight passed, the feedback
        shows the robot at the plan's start (within `plan.start_tolerance_rad`) and not in error, and
        the command stream passes `check_stream`. `on_progress(fraction, message)` is called about
        every 10 % of the stream. `cancel` set from another thread stops like `stop()`. A `stop()`
        before the run starts does not carry over. Raises RuntimeError if a run is already in progress.
        """
        if not self._running.acquire(blocking=False):
            raise RuntimeError("Dispatcher.run: a dispatch is already running on this dispatcher")
        try:
            return self._run(prepared, armed, on_progress, cancel)
        finally:
            self._running.release()

    def _run(self, prepared: Prepared, armed: bool, on_progress, cancel) -> DispatchRecord:
        self._stop_requested.clear()
        self._estop_requested = False
        self._cancel = cancel
        log = _Log()
        p = prepared.plan
        pc = self.config.plan_config

        def record(outcome: str, reason: str) -> DispatchRecord:
            return self._record(log, outcome, reason, p)

        why, q_actual, mode = self._refusal(prepared, armed)
        if not why and len(p.t) > 1 and not np.allclose(np.diff(p.t), self.config.servo_period_s, rtol=0, atol=1e-9):
            why = (f"the plan's samples are not spaced at this dispatcher's servo period "
                   f"({self.config.servo_period_s:.3f} s): prepare with the same DispatchConfig")
        if why:
            return record("refused", why)
        q0 = p.q[0]
        stream = np.concatenate([_lead_in(q_actual, q0, pc), p.q[1:]])
        bad = check_stream(stream, self.model, pc, p.T_world_base)
        if bad:
            return record("refused", f"the command stream fails its own limit check: {bad}")
        offset = len(stream) - len(p.q)  # stream index of plan sample k is k + offset
        tool_at = {min(k + offset + 1, len(stream) - 1): int(v) for k, v in p.gripper_events}
        self._t0 = self._last_fb = self._clock()
        self._seen = self.client.feedback_count
        try:
            if mode == RobotMode.DISABLED:
                self._enable()
            self._t0 = self._clock()
            self._stream(stream, tool_at, log, on_progress)
            self._settle(stream[-1], log)
        except _Abort as a:
            self._halt(a.outcome, log)
            return record(a.outcome, a.reason)
        return record("completed", f"{len(log.t_sent)} ServoJ sent over {log.t_sent[-1]:.2f} s; settled at the "
                                   f"last sample (max tracking error {max(log.err, default=0.0):.4f} rad)")

    def _refusal(self, prepared: Prepared, armed: bool) -> tuple[str, np.ndarray, int]:
        """Why not to send anything ("" to go), the actual joints and the RobotMode, from feedback only."""
        if not armed:
            return "not armed: arm the dispatch to send it", np.zeros(6), 0
        pf = prepared.preflight
        if not pf.ok:
            return "pre-flight failed: " + "; ".join(f"{c.name}: {c.detail}" for c in pf.failures), np.zeros(6), 0
        try:
            fb = self.client.latest_feedback(max(self.config.feedback_timeout_s, 0.5))
        except (DobotTimeout, DobotConnectionError) as e:
            return f"no feedback from the robot: {e}", np.zeros(6), 0
        q, mode = fb.q_actual_rad, int(fb.robot_mode)
        if mode not in (RobotMode.ENABLE, RobotMode.DISABLED):
            name = RobotMode(mode).name if mode in RobotMode._value2member_map_ else str(mode)
            return (f"the robot is in RobotMode {mode} ({name}); it should be enabled and idle (5) or "
                    "disabled (4): clear errors and finish other motions first"), q, mode
        d = np.abs(q - prepared.plan.q[0])
        j = int(np.argmax(d))
        tol = self.config.plan_config.start_tolerance_rad
        if d[j] > tol:
            return (f"the robot is not at the plan's start: {JOINT_NAMES[j]} is {d[j]:.3f} rad away (tolerance "
                    f"{tol:.3f} rad); prepare again from the current joints"), q, mode
        return "", q, mode

    def _enable(self) -> None:
        try:
            self.client.enable()
        except DobotError as e:
            raise _Abort("controller-error", f"EnableRobot() failed: {e}") from None
        except (DobotConnectionError, DobotTimeout, OSError) as e:
            raise _Abort("lost-connection", f"EnableRobot(): {e}") from None
        deadline = self._clock() + self.config.settle_timeout_s
        while True:
            fb = self._poll(None, check_mode=False)
            if fb is not None and fb.robot_mode == RobotMode.ENABLE:
                return
            if self._clock() > deadline:
                raise _Abort("controller-error", "the robot did not report enabled (RobotMode 5) after EnableRobot()")
            self._sleep(_POLL_S)

    def _stream(self, stream: np.ndarray, tool_at: dict[int, int], log: _Log, on_progress) -> None:
        period, n = self.config.servo_period_s, len(stream)
        every = max(1, n // 10)
        for i, q in enumerate(stream):
            due = self._t0 + i * period
            while self._clock() < due:
                self._poll(log)
                self._sleep(_POLL_S)
            self._poll(log)
            self._send(lambda: self.client.servoj(np.rad2deg(q), t=period))
            log.t_sent.append(self._clock() - self._t0)
            log.q_sent.append(q.copy())
            if i in tool_at:
                v = tool_at[i]
                self._send(lambda: self.client.tool_do_instant(1, bool(v)))
                log.events.append((self._clock() - self._t0, v))
            if on_progress is not None and (i % every == 0 or i == n - 1):
                on_progress((i + 1) / n, f"ServoJ {i + 1}/{n}")

    def _send(self, fn) -> None:
        with self._lock:
            self._check_stop()
            try:
                fn()
            except DobotError as e:
                raise _Abort("controller-error", str(e)) from None
            except DobotProtocolError as e:
                raise _Abort("controller-error", f"unreadable reply: {e}") from None
            except (DobotConnectionError, DobotTimeout, OSError) as e:
                raise _Abort("lost-connection", f"dashboard: {e}") from None

    def _check_stop(self) -> None:
        if self._estop_requested:
            raise _Abort("stopped", "emergency stop pressed (EmergencyStop(1)); release it with EmergencyStop(0), "
                                    "ClearError(), EnableRobot()")
        if self._stop_requested.is_set():
            raise _Abort("stopped", "stopped by the operator")
        if self._cancel is not None and self._cancel.is_set():
            raise _Abort("stopped", "cancelled")

    def _poll(self, log: _Log | None, check_mode: bool = True):
        """Take a new feedback packet if one arrived, log it (unless `log` is None) and check it; raise
        _Abort on any stop condition."""
        self._check_stop()
        now = self._clock()
        try:
            count = self.client.feedback_count
            fb = self.client.latest_feedback(self.config.feedback_timeout_s) if count != self._seen else None
        except (DobotTimeout, DobotConnectionError) as e:
            raise _Abort("lost-connection", f"feedback: {e}") from None
        if fb is None:
            if now - self._last_fb > self.config.feedback_timeout_s:
                raise _Abort("lost-connection", f"no feedback packet for {now - self._last_fb:.3f} s "
                                                f"(limit {self.config.feedback_timeout_s:.3f} s)")
            return None
        self._seen, self._last_fb = count, now
        q = fb.q_actual_rad
        err = self._tracking_error(q, log) if log is not None else 0.0
        if log is not None:
            log.t_fb.append(now - self._t0)
            log.q_fb.append(q)
            log.mode_fb.append(int(fb.robot_mode))
            log.err.append(err)
        mode = int(fb.robot_mode)
        if check_mode and mode in (RobotMode.ERROR, RobotMode.COLLISION, RobotMode.DISABLED, RobotMode.POWEROFF):
            raise _Abort("controller-error", self._mode_reason(mode))
        if err > self.config.max_tracking_error_rad:
            limit = self.config.max_tracking_error_rad
            raise _Abort("deviation", f"tracking error {err:.3f} rad exceeds {limit:.3f} rad at t = {now - self._t0:.2f} s")
        return fb

    def _mode_reason(self, mode: int) -> str:
        text = {9: "error (alarm)", 11: "collision", 4: "disabled", 3: "powered off"}[mode]
        reason = f"RobotMode {mode} ({text}) during the dispatch"
        if mode == RobotMode.ERROR:
            try:
                reason += f"; alarms {list(self.client.alarms())}"
            except Exception:
                pass
        return reason

    def _tracking_error(self, q: np.ndarray, log: _Log) -> float:
        """Max-joint error against the nearest of the commands in force: the last TRACKING_WINDOW sent
        (before the first, the joints the stream started from)."""
        if not log.q_sent:
            return 0.0
        recent = np.asarray(log.q_sent[-TRACKING_WINDOW:])
        return float(np.min(np.max(np.abs(recent - q), axis=1)))

    def _settle(self, q_last: np.ndarray, log: _Log) -> None:
        deadline = self._clock() + self.config.settle_timeout_s
        while True:
            fb = self._poll(log)
            if (fb is not None and fb.robot_mode == RobotMode.ENABLE
                    and float(np.max(np.abs(fb.q_actual_rad - q_last))) <= SETTLE_TOL_RAD):
                return
            if self._clock() > deadline:
                raise _Abort("deviation", f"the arm did not settle at the last sample within "
                                          f"{self.config.settle_timeout_s:.1f} s")
            self._sleep(_POLL_S)

    def _halt(self, outcome: str, log: _Log) -> None:
        """Stop() after an abort (best effort: with a lost feedback link the dashboard may still work),
        then watch the arm come to rest for a moment."""
        with self._lock:
            try:
                self.client.stop()
            except Exception:
                pass
        deadline = self._clock() + 0.3
        while self._clock() < deadline and outcome != "lost-connection":
            try:
                count = self.client.feedback_count
                if count != self._seen:
                    fb = self.client.latest_feedback(self.config.feedback_timeout_s)
                    self._seen = count
                    log.t_fb.append(self._clock() - self._t0)
                    log.q_fb.append(fb.q_actual_rad)
                    log.mode_fb.append(int(fb.robot_mode))
                    log.err.append(self._tracking_error(fb.q_actual_rad, log))
                    if fb.robot_mode != RobotMode.RUNNING:
                        return
            except Exception:
                return
            self._sleep(_POLL_S)

    def _record(self, log: _Log, outcome: str, reason: str, p: Plan) -> DispatchRecord:
        f = np.asarray
        return DispatchRecord(
            outcome=outcome, reason=reason,
            t_sent=f(log.t_sent, dtype=np.float64), q_sent=f(log.q_sent, dtype=np.float64).reshape(-1, 6),
            t_feedback=f(log.t_fb, dtype=np.float64), q_feedback=f(log.q_fb, dtype=np.float64).reshape(-1, 6),
            mode_feedback=f(log.mode_fb, dtype=np.int64), tracking_error_rad=f(log.err, dtype=np.float64),
            gripper_events=list(log.events), planned_t=p.t.copy(), planned_q=p.q.copy(),
        )


# Closing the loop ---------------------------------------------------------------------------------


def _held_interval(record: DispatchRecord) -> tuple[float | None, float | None]:
    """(t_close, t_open) of the executed gripper events: the first close, the first open after it (None
    when it never happened)."""
    t_close = next((t for t, v in record.gripper_events if v == 1), None)
    if t_close is None:
        return None, None
    return t_close, next((t for t, v in record.gripper_events if v == 0 and t >= t_close), None)


def _executed_tcp(record: DispatchRecord, model: Nova2Model, t0: float, t1: float, period: float) -> np.ndarray:
    """TCP poses (N, 4, 4) of the executed joint stream (feedback), resampled at `period` over [t0, t1]."""
    t = np.append(np.arange(t0, t1, period), t1)
    q = np.stack([np.interp(t, record.t_feedback, record.q_feedback[:, j]) for j in range(6)], axis=1)
    return model.fk_batch(q)


def execution_from_dispatch(trial, record: DispatchRecord, source: str, world=None, *,
                            model: Nova2Model | None = None, period_s: float = 0.03) -> Execution:
    """The Execution of a dispatch, judged on the embedded tabletop when `world` is given.

    With a world (closing the loop in simulation), the executed joint stream (q_feedback) becomes TCP
    poses with `model.fk`, resampled at `period_s`, and only the part between the executed ToolDO close
    and open events is judged with `pipeline.sim.execute`: the object is held exactly while the gripper
    was closed, and the close pose the arm actually reached is the grasp. Approach and retreat are not
    judged (as for the kinematic executor, which also starts at the grasp). A dispatch that did not
    complete is never a success, whatever the world check says (its details are kept).

    Without a world there is no success check: the verdict says success=False with details
    {"judged": False} and a reason asking for a human annotation; callers should not store it as a
    verdict (the `dispatch` command does not).

    Args:
        source: "simulated-controller" or "real-robot".
        model: the arm model of the dispatch (default `Nova2Model()`, the tabletop gripper's TCP).
    """
    if source not in ("simulated-controller", "real-robot"):
        raise ValueError(f"source: expected 'simulated-controller' or 'real-robot', got {source!r}")
    model = model or Nova2Model()
    traj = trial.outputs.get("optimize")
    traj = traj.trajectory if traj is not None else trial.outputs.get("retarget")
    rec = record.to_record()
    rec["planned_T_world_tcp"] = model.fk_batch(record.planned_q)
    if traj is not None:
        rec["xi_T_world_ee"] = traj.T_world_ee
    t_close, t_open = _held_interval(record)
    dispatch = {"outcome": record.outcome, "reason": record.reason, "t_close": t_close, "t_open": t_open,
                "max_tracking_error_rad": record.max_tracking_error_rad, "judged": world is not None}
    source_name = traj.source if traj is not None else ""
    if world is None:
        verdict = Verdict(False, source, {"dispatch": dispatch, "judged": False},
                          f"not judged: no success check without the embedded tabletop; annotate the outcome "
                          f"(dispatch {record.outcome}: {record.reason})")
        return Execution(verdict=verdict, trajectory_source=source_name, record=rec)
    grasp = trial.outputs["grasp"]
    if t_close is None or len(record.t_feedback) == 0:
        verdict = Verdict(False, source, {"dispatch": dispatch, "judged": True},
                          f"failed: the gripper never closed (dispatch {record.outcome}: {record.reason})")
        return Execution(verdict=verdict, trajectory_source=source_name, record=rec)
    from pipeline.sim import execute

    t_end = min(t_open if t_open is not None else record.t_feedback[-1], float(record.t_feedback[-1]))
    T_held = _executed_tcp(record, model, t_close, max(t_end, t_close), period_s)
    verdict, sim_record = execute(world, T_held, T_held[0], grasp.object_name)
    dispatch["grasp_offset_m"] = float(np.linalg.norm(T_held[0][:3, 3] - grasp.T_world_grasp[:3, 3]))
    details = {**verdict.details, "dispatch": dispatch, "judged": True}
    success = bool(verdict.success and record.outcome == "completed")
    reason = verdict.reason if record.outcome == "completed" else (
        f"failed: dispatch {record.outcome} ({record.reason}); world check: {verdict.reason}")
    rec["tabletop"] = sim_record
    rec["held_T_world_tcp"] = T_held
    return Execution(verdict=Verdict(success, source, details, reason), trajectory_source=source_name, record=rec)
