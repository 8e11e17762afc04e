"""The app's one link to a robot controller (a Nova 2 or the simulated controller), shared by browsers.

One browser at a time holds the robot: it connected, and only it can dispatch. Every browser sees the
live state and can press Stop or Emergency stop. When the app is bound beyond loopback, dispatching
also needs the token printed on the server's terminal.

The link to the controller is held by a dedicated process (`pipeline.robot.dispatch.DispatchProcess`,
real-time priority where permitted): it streams the ServoJ and watches the feedback, so a busy app (many
browsers, a running stage) can neither starve the 100 ms feedback watchdog nor delay a Stop. The app
sends it the prepared plan, Stop and Emergency stop, and reads the live feedback and the result from it.
A thread of the app waits for the result, which becomes a new version of the execute stage (on the
app's worker) with the verdict stored in the session.
"""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from emboalign_viz.app.restore import session_base, session_calibrated
from pipeline.execute.base import is_judged
from pipeline.execute.controller import execution_from_dispatch
from pipeline.robot import dispatch as dp
from pipeline.robot.codes import ROBOT_MODES, alarm_meaning
from pipeline.robot.model import Nova2Model
from pipeline.robot.setup import check_setup_limits
from pipeline.robot.sim_loop import attach_tabletop
from pipeline.robot.simulator import HOME_Q_RAD, start_on_free_loopback

Listener = Callable[[str], None]
SOURCES = {"simulated controller": "simulated-controller", "real robot": "real-robot"}
STATUS_PERIOD_S = 0.1  # live state pushed to the browsers at most this often


def new_token() -> str:
    """A dispatch token for a server bound beyond loopback (printed on its terminal)."""
    return secrets.token_hex(4)


@dataclass(frozen=True)
class LinkStatus:
    """What the dispatch panel shows about the link."""

    connected: bool
    holder: int | None  # client id of the browser holding the robot
    host: str = ""
    kind: str = ""  # "simulated controller" | "real robot"
    mode: int | None = None
    mode_name: str = ""
    q_deg: tuple[float, ...] | None = None
    tool_pose: tuple[float, ...] | None = None  # mm, deg
    errors: str = ""
    dispatching: bool = False
    progress: str = ""
    last_outcome: str = ""
    priority: str = ""  # the scheduling the streaming process obtained


class RobotLink:
    """Args:
        state: returns the open `AppState` (the trial to dispatch), or None.
        token: required to dispatch when not None (the app is reachable beyond loopback).
        model: the Nova 2 model (tool transform included); built on first use by default.
        config: the dispatch limits (`pipeline.robot.dispatch.DispatchConfig`; None: the defaults).
    """

    def __init__(self, state: Callable[[], Any], *, token: str | None = None, model: Nova2Model | None = None,
                 config=None) -> None:
        self._state = state
        self.config = config  # a pipeline.robot.dispatch.DispatchConfig; None: its defaults
        self.token = token
        self._model = model
        self.setup = None  # a pipeline.robot.setup.RobotSetup (tool, base, joint limits); None: the defaults
        self._lock = threading.RLock()
        self._listeners: list[Listener] = []
        self.process = None  # the DispatchProcess holding the link while connected
        self.holder: int | None = None
        self.host = ""
        self.kind = ""
        self.sim = None  # a SimController this link started itself
        self.follower = None  # the tabletop object following the simulated gripper (sim_loop)
        self.prepared = None
        self.last_record = None
        self.last_error = ""
        self._progress = ""
        self._thread: threading.Thread | None = None
        self._poll_stop = threading.Event()
        self._poller: threading.Thread | None = None

    # ---- listeners --------------------------------------------------------------------------

    def subscribe(self, fn: Listener) -> Callable[[], None]:
        """Call `fn(kind)` on every change of the link; returns a function that unsubscribes it."""
        with self._lock:
            self._listeners.append(fn)

        def off() -> None:
            with self._lock:
                if fn in self._listeners:
                    self._listeners.remove(fn)
        return off

    def _notify(self, kind: str) -> None:
        with self._lock:
            fns = list(self._listeners)
        for fn in fns:
            try:
                fn(kind)
            except Exception as e:  # a broken panel never stops the link
                self.last_error = f"listener failed: {type(e).__name__}: {e}"

    @property
    def client(self):
        """The link to the controller while connected (the `DispatchProcess`; it reads like a client), or None."""
        return self.process

    @property
    def priority(self) -> str:
        """The scheduling the dispatch process obtained ("" while not connected)."""
        return "" if self.process is None else self.process.priority

    @property
    def model(self) -> Nova2Model:
        """The Nova 2 kinematic model (built on first use)."""
        if self._model is None:
            self._model = Nova2Model()
        return self._model

    def use_setup(self, setup) -> None:
        """Plan with a `RobotSetup` from now on: its tool and joint limits (the arm model) and its base pose
        (a camera-framed session placed by it counts as calibrated, as for `dispatch`)."""
        with self._lock:
            self.setup = setup
            self._model = setup.model()
            self.prepared = None
        self._notify("prepared")

    # ---- connection -------------------------------------------------------------------------

    def connect(self, client_id: int, host: str, dashboard_port: int = 29999, feedback_port: int = 30004,
                kind: str | None = None, timeout_s: float = 2.0) -> tuple[bool, str]:
        """Connect for browser `client_id`, which then holds the robot. Refused while another holds it."""
        with self._lock:
            if self.holder is not None and self.holder != client_id:
                return False, "another browser holds the robot: it must disconnect first"
            if self.process is not None:
                return False, f"already connected to {self.host}"
            kind = kind or ("simulated controller" if host.startswith("127.") or host == "localhost" else "real robot")
            if kind not in SOURCES:
                return False, f"controller kind: expected one of {', '.join(SOURCES)}, got {kind!r}"
            try:
                process = dp.DispatchProcess(host, dashboard_port, feedback_port, model=self.model,
                                             config=self.config or dp.DispatchConfig(), timeout_s=timeout_s).start()
            except Exception as e:
                return False, f"could not connect to {host}:{dashboard_port}/{feedback_port}: {e}"
            self.process, self.holder, self.host, self.kind = process, client_id, host, kind
            self.prepared = None
            self._poll_stop = threading.Event()
            self._poller = threading.Thread(target=self._poll, args=(self._poll_stop,), daemon=True,
                                            name="emboalign-robot-status")
            self._poller.start()
        self._notify("holder")
        return True, f"connected to {host} ({kind}); streaming process: {process.priority}"

    def start_simulator(self, client_id: int) -> tuple[bool, str]:
        """Start a simulated controller on a free loopback address and connect to it."""
        with self._lock:
            if self.holder is not None and self.holder != client_id:
                return False, "another browser holds the robot: it must disconnect first"
            if self.sim is None:
                try:
                    self.sim = start_on_free_loopback()
                except OSError as e:
                    return False, str(e)
            host = self.sim.host
        return self.connect(client_id, host, kind="simulated controller")

    def disconnect(self, client_id: int | None) -> tuple[bool, str]:
        """Drop the connection (the holder, or None for the app itself). Stops a running dispatch first."""
        with self._lock:
            if self.process is None:
                return False, "not connected"
            if client_id is not None and self.holder != client_id:
                return False, "only the browser that holds the robot can disconnect it"
            process, self.process, self.holder = self.process, None, None
            if self.dispatching:
                process.stop()
            self._poll_stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5)
        process.close()  # never raises; ends the process (a dispatch still running is stopped there)
        self._notify("holder")
        return True, "disconnected"

    def client_left(self, client_id: int) -> None:
        """A browser closed: if it held the robot, stop any motion and let the robot go."""
        if self.holder == client_id:
            self.disconnect(client_id)

    def close(self) -> None:
        """Let the robot go and stop the simulated controller, if any (the app is closing)."""
        if self.follower is not None:
            self.follower.detach()
            self.follower = None
        if self.process is not None:
            self.disconnect(None)
        if self.sim is not None:
            self.sim.stop()
            self.sim = None

    # ---- live state -------------------------------------------------------------------------

    def _poll(self, stop: threading.Event) -> None:
        while not stop.wait(STATUS_PERIOD_S):
            self._notify("status")

    def feedback(self):
        """The latest feedback packet, or None."""
        process = self.process
        if process is None:
            return None
        try:
            return process.latest_feedback(max_age_s=1.0)
        except Exception:
            return None

    def current_q(self) -> np.ndarray | None:
        """The robot's joints (rad) from feedback, or None."""
        fb = self.feedback()
        return None if fb is None else np.radians(np.asarray(fb.q_actual, dtype=np.float64))

    @property
    def dispatching(self) -> bool:
        """Whether a dispatch is sending a trial now (the app's thread waits for its result)."""
        return self._thread is not None and self._thread.is_alive()

    def status(self) -> LinkStatus:
        """What every browser shows of the robot now (with the alarms' meaning in an error state)."""
        fb = self.feedback()
        errors = self.last_error
        process = self.process
        if fb is not None and int(fb.robot_mode) == 9 and process is not None and not self.dispatching:
            try:
                alarms = process.alarms()
                errors = "; ".join(f"{a}: {alarm_meaning(a)}" for a in alarms) or "error state (no alarm id)"
            except Exception as e:
                errors = f"error state ({e})"
        rec = self.last_record
        return LinkStatus(
            connected=self.process is not None, holder=self.holder, host=self.host, kind=self.kind,
            mode=None if fb is None else int(fb.robot_mode),
            mode_name="" if fb is None else str(ROBOT_MODES.get(int(fb.robot_mode), "?")),
            q_deg=None if fb is None else tuple(float(x) for x in fb.q_actual),
            tool_pose=None if fb is None else tuple(float(x) for x in fb.tool_vector_actual),
            errors=errors, dispatching=self.dispatching, progress=self._progress,
            last_outcome="" if rec is None else f"{rec.outcome}: {rec.reason}", priority=self.priority)

    # ---- plan, dry run, dispatch ------------------------------------------------------------

    def prepare(self, q_current: np.ndarray | None = None):
        """Plan the trial from the robot's current joints (or the given ones) and run the pre-flight."""
        st = self._state()
        if st is None:
            raise RuntimeError("no session is open")
        for stage in ("grasp", "optimize"):
            if st.output(stage) is None:
                raise RuntimeError(f"{stage} has not run: press Next step until Optimize is done")
        q = self.current_q() if q_current is None else np.asarray(q_current, dtype=np.float64)
        if q is None:
            q = HOME_Q_RAD.copy()  # not connected: plan from the home pose (dry run only)
        calibrated = T_world_base = None
        if st.session is not None and self.setup is not None:
            T_world_base, calibrated, _ = session_base(st.session, st.trial, self.setup)
        elif st.session is not None:
            calibrated = session_calibrated(st.session, st.trial)
        prepared = dp.prepare(st.trial, self.model, q, self.config or dp.DispatchConfig(), calibrated=calibrated,
                              T_world_base=T_world_base)
        if self.setup is not None:
            prepared = check_setup_limits(prepared, self.setup)
        with self._lock:
            self.prepared = prepared
        self._notify("prepared")
        return prepared

    def dispatch(self, client_id: int, token: str | None = None) -> tuple[bool, str]:
        """Send the prepared trial (on a thread). Needs: the holder, the token if required, a passing pre-flight."""
        with self._lock:
            if self.process is None:
                return False, "not connected to a controller"
            if self.holder != client_id:
                return False, "another browser holds the robot"
            if self.token is not None and (token or "").strip() != self.token:
                return False, "wrong or missing dispatch token (printed on the server's terminal)"
            if self.dispatching:
                return False, "a dispatch is already running"
            prepared = self.prepared
            if prepared is None:
                return False, "run the pre-flight first"
            if not prepared.preflight.ok:
                return False, "the pre-flight failed: " + "; ".join(c.detail for c in prepared.preflight.failures)
            self._follow_on_tabletop()
            process = self.process
            try:
                process.run(prepared, armed=True, model=self.model, config=self.config or dp.DispatchConfig(),
                            on_progress=self._on_progress)
            except Exception as e:
                return False, f"could not start the dispatch: {e}"
            self._thread = threading.Thread(target=self._run, args=(process, self.kind),
                                            name="emboalign-dispatch", daemon=True)
            self._progress = "starting"
            self._thread.start()
        self._notify("dispatch")
        return True, "dispatching"

    def _follow_on_tabletop(self) -> None:
        """On our own simulated controller and the embedded tabletop, the grasped object follows the
        gripper while tool DO1 is on (`pipeline.robot.sim_loop`), so the scene shows it being carried."""
        if self.follower is not None:
            self.follower.detach()
            self.follower = None
        st = self._state()
        if self.sim is None or st is None or st.trial.world is None or st.output("grasp") is None:
            return
        self.follower = attach_tabletop(self.sim, st.trial.world, st.output("grasp"), model=self.model)

    def _on_progress(self, fraction: float, text: str = "") -> None:
        self._progress = f"{100 * fraction:.0f}% {text}".strip()

    def _run(self, process, kind: str) -> None:
        """Wait for the dispatch process's record and store it (on this app thread, not the stream's)."""
        record = process.wait()
        if record is None:  # no record: the process failed or ended; reported, never raised into the server
            self.last_error = process.state().error or "the dispatch ended without a record"
            self._progress = ""
            self._notify("dispatch")
            return
        self.last_record = record
        self._progress = ""
        self._store(record, kind)
        self._notify("dispatch")

    def _store(self, record, kind: str) -> None:
        st = self._state()
        if st is None:
            return
        host = self.host

        def job() -> None:
            ex = execution_from_dispatch(st.trial, record, SOURCES[kind], world=st.trial.world)
            st.trial.record_execution(ex, backend=f"dobot:{host}", note=f"{record.outcome} ({kind})")
            if st.session is not None and is_judged(ex.verdict):
                st.session.add_verdict(ex.verdict)

        deadline = time.monotonic() + 120
        while True:  # the worker may be running a stage: wait for it, never drop what was executed
            ok, msg = st.submit_edit("store the dispatched execution", job)
            if ok or "busy" not in msg or time.monotonic() > deadline:
                break
            st.wait_idle(5)
        if not ok:
            self.last_error = f"could not store the execution: {msg}"

    def stop(self) -> tuple[bool, str]:
        """Stop motion now (any browser may)."""
        process = self.process
        if process is None:
            return False, "not connected"
        dispatching = self.dispatching
        if not process.stop():  # the process sends it; nothing it streams can follow the Stop()
            return False, "Stop failed: the streaming process did not confirm it"
        return True, "stopping the dispatch" if dispatching else "sent Stop()"

    def emergency_stop(self) -> tuple[bool, str]:
        """Emergency stop (any browser may); recover with EmergencyStop(0), ClearError, EnableRobot."""
        process = self.process
        if process is None:
            return False, "not connected"
        try:
            process.emergency_stop()
        except Exception as e:
            return False, f"EmergencyStop failed: {e}"
        return True, "sent EmergencyStop(1)"

    def recover(self) -> tuple[bool, str]:
        """Release the emergency stop, clear the error and enable the arm again."""
        process = self.process
        if process is None:
            return False, "not connected"
        try:
            try:
                process.call("emergency_stop", False)
            except Exception:
                pass  # not pressed
            process.clear_error()
            process.enable()
        except Exception as e:
            return False, f"recovery failed: {e}"
        self.last_error = ""
        return True, "released the emergency stop, cleared the error, enabled the arm"
