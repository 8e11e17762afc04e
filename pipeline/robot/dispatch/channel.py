"""The dispatch process's side of its channel: it owns the controller link and runs the `Dispatcher`.

`serve` is the body of the process that `process.DispatchProcess` spawns. It raises its own scheduling
priority first (`raise_priority`: SCHED_FIFO where permitted, else a lower niceness, else none; never an
error), connects one `DobotClient` (dashboard and feedback), reports ready, then answers the app over a
`multiprocessing` Pipe until told to close or until the app goes away (the pipe closes: a running
dispatch is stopped first, as a lost operator link must).

Messages are tuples. App -> process: `(op, req_id, *args)` with op one of
- "run" (prepared, armed, model, config): start a dispatch on its own thread (one at a time);
- "stop": `Dispatcher.stop()` (Stop() now; a running dispatch ends "stopped");
- "estop": `Dispatcher.emergency_stop()` (EmergencyStop(1));
- "call" (name, args): one of the `CALLS` of `DobotClient` (on a call thread, so a stop never waits
  behind it on the pipe);
- "close": stop a running dispatch, drop the link, exit.
Process -> app: ("ready", ok, text); ("state", feedback | None, t_feedback, feedback_error); ("progress",
fraction, text); ("reply", req_id, ok, value | (error type, text)); ("result", DispatchRecord);
("run-error", text). Times are `time.monotonic()`, which is one clock for every process on the host.
"""

from __future__ import annotations

import os
import queue
import signal
import threading
import time

from pipeline.robot.client import DobotClient
from pipeline.robot.dispatch.limits import DispatchConfig
from pipeline.robot.dispatch.stream import Dispatcher

CALLS = frozenset({"alarms", "clear_error", "enable", "disable", "emergency_stop", "robot_mode", "stop",
                   "get_angle", "get_pose", "get_tool_do", "speed_factor", "power_on"})
FIFO_PRIORITY = 20  # above every SCHED_OTHER task; low among real-time ones (the kernel's own are ~50)
NICENESS = (-10, -5, -1)  # tried in turn when SCHED_FIFO is not permitted


def raise_priority(realtime: bool = True) -> str:
    """Give the calling thread (and the threads it starts later) real-time priority where allowed.

    Tries SCHED_FIFO, then a lower niceness; returns what was obtained, in words. Never raises.
    """
    if not realtime:
        return "normal (not requested)"
    why = "os.sched_setscheduler is not available"
    if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
            return f"SCHED_FIFO priority {FIFO_PRIORITY}"
        except OSError as e:
            why = f"SCHED_FIFO not permitted ({e.strerror or e})"
    for nice in NICENESS:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            return f"nice {os.getpriority(os.PRIO_PROCESS, 0)} ({why})"
        except (OSError, AttributeError):
            continue
    return f"normal ({why}; a negative nice is not permitted either)"


class _Server:
    """The process's state: the client, the dispatcher, its run thread, the outgoing pipe."""

    def __init__(self, conn, client: DobotClient, state_period_s: float) -> None:
        self.conn, self.client = conn, client
        self.dispatcher = Dispatcher(client, None, DispatchConfig())  # model and config come with each run
        self.state_period_s = state_period_s
        self._send_lock = threading.Lock()
        self._closing = threading.Event()
        self._run_thread: threading.Thread | None = None
        self._calls: queue.Queue = queue.Queue()

    def send(self, *msg) -> None:
        """Send one message to the app; a closed pipe means the app has gone (the loop then exits)."""
        with self._send_lock:
            try:
                self.conn.send(msg)
            except (OSError, EOFError, ValueError):
                self._closing.set()

    @property
    def running(self) -> bool:
        return self._run_thread is not None and self._run_thread.is_alive()

    # -- threads ---------------------------------------------------------------------------------

    def publish(self) -> None:
        """Send the latest feedback packet (and when it arrived) every `state_period_s`."""
        seen, t_fb = -1, 0.0
        while not self._closing.wait(self.state_period_s):
            count = self.client.feedback_count
            fb, err = None, "no feedback packet yet"
            if count != seen:
                seen, t_fb = count, time.monotonic()
            if count:  # with a packet in hand latest_feedback returns at once, however old it is
                try:
                    fb, err = self.client.latest_feedback(max_age_s=1e9), ""
                except Exception as e:  # the link was closed: the app shows why
                    err = str(e)
            self.send("state", fb, t_fb, err)

    def serve_calls(self) -> None:
        """Run the app's client calls one after the other (a silent link blocks here, not the pipe)."""
        while True:
            item = self._calls.get()
            if item is None:
                return
            req_id, name, args = item
            try:
                value = getattr(self.client, name)(*args)
                self.send("reply", req_id, True, value)
            except Exception as e:
                self.send("reply", req_id, False, (type(e).__name__, str(e)))

    def _run(self, prepared, armed: bool) -> None:
        try:
            record = self.dispatcher.run(prepared, armed=armed,
                                         on_progress=lambda f, text: self.send("progress", float(f), text))
        except Exception as e:  # reported to the app, never lost
            self.send("run-error", f"{type(e).__name__}: {e}")
            return
        self.send("result", record)

    # -- requests --------------------------------------------------------------------------------

    def handle(self, msg) -> bool:
        """Answer one request; False when the process should exit."""
        op, req_id, args = msg[0], msg[1], msg[2:]
        if op == "stop":
            self.dispatcher.stop()  # never raises
            self.send("reply", req_id, True, None)
        elif op == "estop":
            try:
                self.dispatcher.emergency_stop()
                self.send("reply", req_id, True, None)
            except Exception as e:
                self.send("reply", req_id, False, (type(e).__name__, str(e)))
        elif op == "run":
            prepared, armed, model, config = args
            if self.running:
                self.send("reply", req_id, False, ("RuntimeError", "a dispatch is already running"))
            else:
                self.dispatcher.model, self.dispatcher.config = model, config
                self._run_thread = threading.Thread(target=self._run, args=(prepared, bool(armed)),
                                                    name="dispatch-run", daemon=True)
                self._run_thread.start()
                self.send("reply", req_id, True, None)
        elif op == "call":
            name, call_args = args
            if name not in CALLS:
                self.send("reply", req_id, False, ("ValueError", f"{name!r} is not a call the dispatch process makes"))
            else:
                self._calls.put((req_id, name, tuple(call_args)))
        elif op == "close":
            self.shutdown()
            self.send("reply", req_id, True, None)
            return False
        else:
            self.send("reply", req_id, False, ("ValueError", f"unknown request {op!r}"))
        return True

    def shutdown(self) -> None:
        """Stop a running dispatch (it records and returns), then drop the link."""
        if self.running:
            self.dispatcher.stop()
            self._run_thread.join(timeout=5.0)
        self._calls.put(None)
        self._closing.set()
        self.client.close()


def serve(conn, host: str, dashboard_port: int, feedback_port: int, timeout_s: float, realtime: bool,
          state_period_s: float) -> None:
    """The dispatch process: priority, link, then requests until "close" or until the app goes away."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the app's to handle (it sends "stop")
    priority = raise_priority(realtime)
    try:
        client = DobotClient(host, dashboard_port, feedback_port, timeout_s=timeout_s).connect()
    except Exception as e:
        conn.send(("ready", False, f"{type(e).__name__}: {e}"))
        conn.close()
        return
    server = _Server(conn, client, state_period_s)
    server.send("ready", True, priority)
    for target, name in ((server.publish, "dispatch-state"), (server.serve_calls, "dispatch-calls")):
        threading.Thread(target=target, name=name, daemon=True).start()
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):  # the app went away: stop the arm before letting it go
                server.shutdown()
                return
            if not server.handle(msg):
                return
    finally:
        conn.close()
