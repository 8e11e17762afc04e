"""The ServoJ stream in a dedicated process: `DispatchProcess` is the app's (or the CLI's) handle on it.

The process (`channel.serve`, started with multiprocessing's "spawn" context) owns the one link to the
controller and runs the `Dispatcher`, so the 30 ms stream and its 100 ms feedback watchdog never wait on
the app's threads or its interpreter lock; it asks for SCHED_FIFO (else a lower niceness) and reports what
it got as `priority`. The app sends it the `Prepared` plan (numpy arrays pickle), start, stop and
e-stop, and reads its state: the latest feedback, the progress, and at the end the `DispatchRecord`.

The handle reads like a client for the app's live state (`latest_feedback`, `feedback_count`, `alarms`,
`clear_error`, `enable`, `robot_mode`, `call`). Cleanup: `close()` (or the context manager, or the
handle being collected, or interpreter exit) ends the process; the process also ends, stopping a running
dispatch first, when the app's end of the pipe closes, so a crashed app leaves no stream behind.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Any, Callable

from pipeline.robot.client import DobotConnectionError, DobotTimeout
from pipeline.robot.dispatch.channel import serve
from pipeline.robot.dispatch.limits import DispatchConfig
from pipeline.robot.dispatch.prepare import Prepared
from pipeline.robot.dispatch.stream import DispatchRecord
from pipeline.robot.feedback import FEEDBACK_PORT, Feedback
from pipeline.robot.model import Nova2Model
from pipeline.robot.protocol import DASHBOARD_PORT

STATE_PERIOD_S = 0.02  # the process sends the latest feedback this often
_ERRORS = {"DobotTimeout": DobotTimeout, "DobotConnectionError": DobotConnectionError, "ValueError": ValueError,
           "RuntimeError": RuntimeError}


class DispatchProcessError(RuntimeError):
    """The dispatch process answered a request with an error (its type and message are in the text)."""


@dataclass(frozen=True)
class DispatchState:
    """What the app shows of the dispatch process now.

    alive: the process runs and holds the link; running: a dispatch is streaming; fraction, progress:
    the last progress report; feedback, feedback_age_s: the newest packet and how old it is (None, inf
    before the first); record: the last finished dispatch (its outcome and reason); error: why the last
    dispatch produced no record, or why the process ended; priority: what scheduling the process got.
    """

    alive: bool
    running: bool
    fraction: float
    progress: str
    feedback: Feedback | None
    feedback_age_s: float
    record: DispatchRecord | None
    error: str
    priority: str

    @property
    def outcome(self) -> str:
        """The last finished dispatch's outcome ("" when none finished)."""
        return "" if self.record is None else self.record.outcome


def _reap(proc, conn) -> None:
    """End the process (finalizer: also at interpreter exit); it stops a running dispatch on EOF."""
    try:
        conn.close()
    except OSError:
        pass
    proc.join(timeout=3.0)
    if proc.is_alive():
        proc.terminate()
        proc.join(timeout=1.0)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=1.0)


class DispatchProcess:
    """A dedicated streaming process for one controller: `with DispatchProcess(host) as d: d.run(p); d.wait()`.

    Args:
        host, dashboard_port, feedback_port: the controller (port 29999 takes every command, 30004 streams
            feedback every 8 ms).
        model, config: the default arm model and limits of `run` (each run may pass its own).
        timeout_s: the client's time-out on every call (as `DobotClient`).
        realtime: ask for SCHED_FIFO / a lower niceness (never an error when refused).
        start_timeout_s: how long `start` waits for the process to import, connect and report ready.
    """

    def __init__(self, host: str, dashboard_port: int = DASHBOARD_PORT, feedback_port: int = FEEDBACK_PORT, *,
                 model: Nova2Model | None = None, config: DispatchConfig | None = None, timeout_s: float = 2.0,
                 realtime: bool = True, start_timeout_s: float = 60.0) -> None:
        self.host, self.dashboard_port, self.feedback_port = host, int(dashboard_port), int(feedback_port)
        self.model, self.config = model, config or DispatchConfig()
        self.timeout_s, self.realtime, self.start_timeout_s = float(timeout_s), bool(realtime), start_timeout_s
        self.priority = ""
        self._proc = None
        self._conn = None
        self._reader: threading.Thread | None = None
        self._send_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._pending: dict[int, list] = {}  # req_id -> [event, ok, value]
        self._lock = threading.Lock()
        self._fb: Feedback | None = None
        self._t_fb = 0.0
        self._fb_error = "no feedback packet yet"
        self._fb_count = 0
        self._running = False
        self._fraction, self._progress = 0.0, ""
        self._record: DispatchRecord | None = None
        self._error = ""
        self._done = threading.Event()
        self._on_progress: Callable[[float, str], None] | None = None
        self._finalizer = None

    # -- lifecycle -------------------------------------------------------------------------------

    def start(self) -> DispatchProcess:
        """Spawn the process and wait until it holds the link; raises DobotConnectionError (with the
        process's reason) when it cannot connect, DobotTimeout when it does not report in time."""
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=serve, name=f"emboalign-dispatch-{self.host}", daemon=True,
                           args=(child, self.host, self.dashboard_port, self.feedback_port, self.timeout_s,
                                 self.realtime, STATE_PERIOD_S))
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent
        self._finalizer = weakref.finalize(self, _reap, proc, parent)
        if not parent.poll(self.start_timeout_s):
            self.close()
            raise DobotTimeout(f"the dispatch process for {self.host} did not report ready within "
                               f"{self.start_timeout_s:.0f} s")
        try:
            _, ok, text = parent.recv()
        except (EOFError, OSError):
            ok, text = False, f"the dispatch process exited (exit code {proc.exitcode})"
        if not ok:
            self.close()
            raise DobotConnectionError(f"could not connect to {self.host}:{self.dashboard_port}/"
                                       f"{self.feedback_port}: {text}")
        self.priority = text
        self._reader = threading.Thread(target=self._read, name=f"emboalign-dispatch-reader-{self.host}",
                                        daemon=True)
        self._reader.start()
        return self

    def close(self) -> None:
        """Stop a running dispatch, drop the link and end the process (idempotent; never raises)."""
        if self._proc is None:
            return
        if self.alive:
            try:
                self._request("close", timeout_s=8.0)
            except Exception:
                pass  # the finalizer below terminates it
        self._finalizer()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=2.0)

    def __enter__(self) -> DispatchProcess:
        return self.start() if self._proc is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        """Whether the process runs (and so holds the link)."""
        return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        """The process id (None before `start`)."""
        return None if self._proc is None else self._proc.pid

    # -- the channel -----------------------------------------------------------------------------

    def _post(self, op: str, *args) -> int:
        req_id = next(self._ids)
        with self._lock:
            self._pending[req_id] = [threading.Event(), False, None]
        with self._send_lock:
            try:
                self._conn.send((op, req_id, *args))
            except (OSError, ValueError, AttributeError) as e:
                with self._lock:
                    self._pending.pop(req_id, None)
                raise DobotConnectionError(f"the dispatch process for {self.host} is gone: {e}") from None
        return req_id

    def _wait_reply(self, req_id: int, timeout_s: float) -> Any:
        with self._lock:
            slot = self._pending[req_id]
        got = slot[0].wait(timeout_s)
        with self._lock:
            self._pending.pop(req_id, None)
        if not got:
            raise DobotTimeout(f"the dispatch process for {self.host} did not answer within {timeout_s:.1f} s")
        ok, value = slot[1], slot[2]
        if ok:
            return value
        kind, text = value
        raise _ERRORS.get(kind, DispatchProcessError)(f"{text}" if kind in _ERRORS else f"{kind}: {text}")

    def _request(self, op: str, *args, timeout_s: float | None = None) -> Any:
        return self._wait_reply(self._post(op, *args), self.timeout_s + 1.0 if timeout_s is None else timeout_s)

    def _read(self) -> None:
        """Take every message from the process; on EOF fail what waits on it."""
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError, TypeError):
                break
            kind = msg[0]
            if kind == "state":
                with self._lock:
                    self._fb, t_fb, self._fb_error = msg[1], msg[2], msg[3]
                    if t_fb != self._t_fb and msg[1] is not None:
                        self._fb_count += 1
                    self._t_fb = t_fb
            elif kind == "progress":
                self._fraction, self._progress = msg[1], msg[2]
                fn = self._on_progress
                if fn is not None:
                    try:
                        fn(msg[1], msg[2])
                    except Exception:  # a caller's printing must not stop the channel
                        pass
            elif kind == "reply":
                with self._lock:
                    slot = self._pending.get(msg[1])
                if slot is not None:
                    slot[1], slot[2] = msg[2], msg[3]
                    slot[0].set()
            elif kind in ("result", "run-error"):
                with self._lock:
                    if kind == "result":
                        self._record, self._error = msg[1], ""
                    else:
                        self._error = f"dispatch failed: {msg[1]}"
                    self._running = False
                self._done.set()
        code = None if self._proc is None else self._proc.exitcode
        with self._lock:
            if self._running:
                self._error = f"the dispatch process ended during the dispatch (exit code {code})"
            elif not self._error:
                self._error = "" if code in (0, None) else f"the dispatch process ended (exit code {code})"
            self._running = False
            self._fb = None
            self._fb_error = "the dispatch process has ended"
            for slot in self._pending.values():
                slot[1], slot[2] = False, ("DobotConnectionError", "the dispatch process has ended")
                slot[0].set()
        self._done.set()

    # -- dispatch --------------------------------------------------------------------------------

    def run(self, prepared: Prepared, *, armed: bool, model: Nova2Model | None = None,
            config: DispatchConfig | None = None, on_progress: Callable[[float, str], None] | None = None) -> None:
        """Start sending `prepared` in the process (returns once it started; `wait` for the record).

        The same refusals as `Dispatcher.run` apply there (not armed, pre-flight, start, stream check);
        they end the run with outcome "refused". Raises RuntimeError while a dispatch is running.
        """
        model = model or self.model
        if model is None:
            raise ValueError("DispatchProcess.run: no arm model (pass model= here or to the constructor)")
        with self._lock:
            if self._running:
                raise RuntimeError("a dispatch is already running in the dispatch process")
            self._running, self._record, self._error = True, None, ""
            self._fraction, self._progress = 0.0, "starting"
            self._done.clear()
            self._on_progress = on_progress
        try:
            self._request("run", prepared, bool(armed), model, config or self.config, timeout_s=30.0)
        except Exception:
            with self._lock:
                self._running = False
            self._done.set()
            raise

    def wait(self, timeout_s: float | None = None) -> DispatchRecord | None:
        """The record of the dispatch `run` started, once it ended (None: timed out, or no record: see
        `state().error`)."""
        if not self._done.wait(timeout_s):
            return None
        return self._record

    def result(self) -> DispatchRecord | None:
        """The last finished dispatch's record (None while running or before the first)."""
        return self._record

    @property
    def running(self) -> bool:
        """Whether a dispatch started by `run` has not ended yet."""
        return self._running

    def stop(self, wait_s: float = 0.5) -> bool:
        """Stop the arm now (Stop() from the process, which sends nothing after it); a running dispatch
        ends "stopped". Never raises; True when the process confirmed within `wait_s`."""
        try:
            req = self._post("stop")
        except Exception:
            return False
        try:
            self._wait_reply(req, wait_s)
            return True
        except Exception:
            return False

    def emergency_stop(self) -> None:
        """Press the software emergency stop (EmergencyStop(1)); raises when it could not be sent."""
        self._request("estop")

    def state(self) -> DispatchState:
        """The process's state now (never blocks on the process)."""
        with self._lock:
            fb, t_fb = self._fb, self._t_fb
            return DispatchState(
                alive=self.alive, running=self._running, fraction=self._fraction, progress=self._progress,
                feedback=fb, feedback_age_s=float("inf") if fb is None else time.monotonic() - t_fb,
                record=self._record, error=self._error, priority=self.priority)

    # -- client-like reads and calls -------------------------------------------------------------

    def latest_feedback(self, max_age_s: float = 0.1) -> Feedback:
        """The newest packet the process has passed on; waits up to `max_age_s` for one that is at most
        that old, then raises DobotTimeout (as `DobotClient.latest_feedback`)."""
        deadline = time.monotonic() + max(max_age_s, 0.0)
        while True:
            with self._lock:
                fb, t, err = self._fb, self._t_fb, self._fb_error
            now = time.monotonic()
            if fb is not None and now - t <= max_age_s:
                return fb
            if now >= deadline:
                age = "none received" if fb is None else f"newest is {now - t:.3f} s old"
                raise DobotTimeout(f"no feedback from {self.host}:{self.feedback_port} within {max_age_s} s "
                                   f"({age})" + (f": {err}" if err else ""))
            time.sleep(0.005)

    @property
    def feedback_count(self) -> int:
        """How many new packets the app has been passed (about one per STATE_PERIOD_S)."""
        return self._fb_count

    def call(self, name: str, *args, timeout_s: float | None = None) -> Any:
        """Call `DobotClient.<name>(*args)` in the process (one of `channel.CALLS`); its error is raised
        here (DobotTimeout, DobotConnectionError, else DispatchProcessError naming the type)."""
        return self._request("call", name, args, timeout_s=timeout_s)

    def alarms(self) -> tuple[int, ...]:
        """The active alarm ids (GetErrorID)."""
        return tuple(self.call("alarms"))

    def robot_mode(self) -> int:
        """RobotMode() from the dashboard."""
        return int(self.call("robot_mode"))

    def clear_error(self) -> None:
        """ClearError()."""
        self.call("clear_error")

    def enable(self) -> None:
        """EnableRobot()."""
        self.call("enable")

