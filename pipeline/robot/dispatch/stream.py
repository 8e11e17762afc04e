"""The guarded ServoJ stream of a prepared trial to a Dobot Nova 2 and its monitoring.

`Dispatcher.run` sends a `Prepared` only when armed, when the pre-flight passed, when the robot's joints
(read from the feedback stream) are at the plan's start and when the stream it is about to send passes
its own limit check (`limits.check_stream`); otherwise it refuses and sends nothing. While streaming it
watches every feedback packet and stops the arm on a tracking deviation, a controller error, lost
feedback or a lost dashboard link, or a stop request. `DispatchRecord` is what happened on the wire.

Gripper: the ToolDO of a gripper event is sent as `ToolDOInstant(1, v)` right after the ServoJ that
follows the event's sample, i.e. when the arm has just reached the grasp (or release) pose and holds
still for the dwell. The queued `ToolDO` would wait in the controller's motion queue behind the
buffered servo targets (and be dropped by a Stop), so its effective time would be unknown; the instant
form takes effect when it is sent, in stream order, and its send time is the recorded event time.

Frames and units: world = robot base unless the plan's `T_world_base` says otherwise; SI inside (m, rad,
s), degrees only at the wire (`DobotClient.servoj`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from pipeline.robot.client import DobotClient, DobotConnectionError, DobotError, DobotTimeout
from pipeline.robot.codes import RobotMode
from pipeline.robot.dispatch.limits import DispatchConfig, check_stream
from pipeline.robot.dispatch.prepare import Prepared
from pipeline.robot.model import JOINT_NAMES, Nova2Model
from pipeline.robot.plan import Plan, PlanConfig
from pipeline.robot.protocol import DobotProtocolError
from pipeline.robot.timing import Move, parametrise

OUTCOMES = ("completed", "stopped", "deviation", "controller-error", "lost-connection", "refused")
TRACKING_WINDOW = 4  # commands: the arm may lag this many servo periods behind the stream (queue, latency)
SETTLE_TOL_RAD = 2e-3  # the arm has settled when idle (RobotMode 5) this close to the last command
_POLL_S = 0.001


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
        """The largest tracking error seen (0 when no feedback was logged)."""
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


class _Abort(Exception):
    """A stop condition met while running: the run ends with `outcome` for `reason`."""

    def __init__(self, outcome: str, reason: str):
        super().__init__(reason)
        self.outcome, self.reason = outcome, reason


def _lead_in(q_from: np.ndarray, q_to: np.ndarray, config: PlanConfig, model: Nova2Model) -> np.ndarray:
    """Commands (M, 6) from the actual joints to the plan's first sample, ending at q_to: the joint line
    time-parametrised like the plan (TOPP-RA, rest to rest, within the joint speed and acceleration limits
    and the TCP speed); q_from itself is not sent."""
    if float(np.max(np.abs(q_to - q_from))) < 1e-9:
        return np.asarray(q_to, dtype=np.float64)[None].copy()
    timed = parametrise(model, [Move(np.stack([q_from, q_to]), 0)], config.kinematic_limits, config.servo_period_s)
    return timed.q[1:]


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
        stream = np.concatenate([_lead_in(q_actual, q0, pc, self.model), p.q[1:]])
        bad = check_stream(stream, self.model, pc, p.T_world_base, q_from=q_actual)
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
            # A packet built just before a ClearError / EnableRobot still says ERROR: the dashboard's
            # RobotMode() answers after every command before it, so it decides (as wait_done does).
            try:
                mode = int(self.client.robot_mode())
            except (DobotError, DobotTimeout, DobotConnectionError) as e:
                return f"could not read RobotMode from the dashboard: {e}", q, mode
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
        shift = 0.0  # time spent waiting for the arm to arrive before a gripper command
        for i, q in enumerate(stream):
            due = self._t0 + shift + i * period
            while self._clock() < due:
                self._poll(log)
                self._sleep(_POLL_S)
            self._poll(log)
            self._send(lambda: self.client.servoj(np.rad2deg(q), t=period))
            log.t_sent.append(self._clock() - self._t0)
            log.q_sent.append(q.copy())
            if i in tool_at:
                v = tool_at[i]
                # Close (or open) only once the arm is where the plan closes it, not where it was
                # commanded to be: a lagging arm would grasp short. The schedule resumes after the wait.
                shift += self._arrive(q, log, "close" if v else "open")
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

    def _arrive(self, q: np.ndarray, log: _Log, what: str) -> float:
        """Wait until the arm's joints are within SETTLE_TOL_RAD of q; returns the seconds waited."""
        start = self._clock()
        deadline = start + self.config.settle_timeout_s
        while True:
            fb = self._poll(log)
            if fb is not None and float(np.max(np.abs(fb.q_actual_rad - q))) <= SETTLE_TOL_RAD:
                return self._clock() - start
            if self._clock() > deadline:
                raise _Abort("deviation", f"the arm did not reach the {what} pose within "
                                          f"{self.config.settle_timeout_s:.1f} s")
            self._sleep(_POLL_S)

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

