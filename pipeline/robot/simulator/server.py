"""The simulated controller's servers: `SimController` listens on the dashboard port (29999: every
command, answered in order on each connection) and the feedback port (30004: one 1440-byte packet
every `period_s`, each in one `sendall`), and a tick thread advances the controller between packets.
`robot_sim_main` serves one until Ctrl-C (`emboalign-viz robot-sim`).

Several instances run side by side on 127.0.0.2, 127.0.0.3, ... with the fixed ports. Losing the
dashboard link halts the arm, as on the real controller.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Callable

import numpy as np

from pipeline.robot.feedback import FEEDBACK_PORT, pack_feedback
from pipeline.robot.model import Nova2Model
from pipeline.robot.protocol import DASHBOARD_PORT, DobotProtocolError, RequestFramer, parse_request
from pipeline.robot.simulator.commands import COMMANDS, execute, reply_line
from pipeline.robot.simulator.controller import HOME_Q_RAD, ControllerState, SimSnapshot

StepHook = Callable[[float, np.ndarray, int], None]


class SimController:
    """A Dobot V4 controller on loopback: `with SimController("127.0.0.2") as sim: ...`."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        dashboard_port: int = DASHBOARD_PORT,
        feedback_port: int = FEEDBACK_PORT,
        period_s: float = 0.008,
        model: Nova2Model | None = None,
        *,
        q0_rad=HOME_Q_RAD,
        powered: bool = True,
        on_request: Callable[[str, str], None] | None = None,
    ):
        """Args:
        model: a Nova2Model (fk_flange, fk, ik); default one without tool. Poses on the wire are
            flange poses whatever the model's tool.
        q0_rad: (6,) starting joints. powered: start powered on (RobotMode 4) or off (3).
        on_request: called with (request text, reply text) for every request, from server threads.
        """
        self.host, self.dashboard_port, self.feedback_port = host, int(dashboard_port), int(feedback_port)
        self.period_s = float(period_s)
        self.model = model if model is not None else Nova2Model(T_flange_tcp=np.eye(4))
        self.on_request = on_request
        self.on_step: StepHook | None = None  # called after every tick with (t, q_rad, tool DO bits)
        self.last_hook_error: BaseException | None = None

        self._lock = threading.RLock()  # guards the state, the connection lists and the request log
        self._state = ControllerState(self.model, q0_rad, powered)
        self._received: list[tuple[float, str]] = []

        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._dash_conns: list[socket.socket] = []
        self._fb_conns: list[socket.socket] = []
        self._t0 = time.monotonic()

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> SimController:
        """Bind both ports and start serving; raises OSError if a port is taken."""
        dash, fb = self._listen(self.dashboard_port), None
        try:
            fb = self._listen(self.feedback_port)
        except OSError:
            dash.close()
            raise
        self._listeners = [dash, fb]
        self._stop.clear()
        self._t0 = time.monotonic()
        for target, args, name in ((self._accept_loop, (dash, True), "dash-accept"),
                                   (self._accept_loop, (fb, False), "fb-accept"),
                                   (self._tick_loop, (), "tick")):
            th = threading.Thread(target=target, args=args, name=f"sim-{self.host}-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, port))
        except OSError:
            s.close()
            raise
        s.listen(8)
        s.settimeout(0.1)
        return s

    def stop(self) -> None:
        """Stop serving and close every connection."""
        self._stop.set()
        with self._lock:
            conns = self._listeners + self._dash_conns + self._fb_conns
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        for th in self._threads:
            if th is not threading.current_thread():
                th.join(timeout=2.0)
        self._threads, self._listeners = [], []

    def __enter__(self) -> SimController:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- introspection -------------------------------------------------------------------------

    def state_snapshot(self) -> SimSnapshot:
        """A consistent copy of the controller's state now."""
        with self._lock:
            return self._state.snapshot(time.monotonic() - self._t0)

    def received(self) -> tuple[tuple[float, str], ...]:
        """Every request received so far as (seconds since start(), text)."""
        with self._lock:
            return tuple(self._received)

    def set_joints(self, q_rad) -> None:
        """Place the arm at `q_rad` (6,), halting any motion (for tests and scripted scenes)."""
        with self._lock:
            self._state.set_joints(q_rad)

    # -- commands --------------------------------------------------------------------------------

    def handle(self, text: str) -> str:
        """Answer one request text with its reply line `ErrorID,{values},echo;` (under 1024 bytes)."""
        with self._lock:
            self._received.append((time.monotonic() - self._t0, text))
        try:
            req = parse_request(text)
            handler = COMMANDS.get(req.key)
        except DobotProtocolError:
            req, handler = None, None
        if handler is None:
            return reply_line(-10000, (), text)
        with self._lock:
            code, values = execute(self._state, req, handler)
        return reply_line(code, values, req.text)

    def _step(self, dt: float) -> None:
        """Advance the controller by dt seconds (under the lock; a test's lagging arm overrides it)."""
        self._state.step(dt)

    # -- servers ---------------------------------------------------------------------------------

    def _accept_loop(self, listener: socket.socket, dashboard: bool) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = listener.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                (self._dash_conns if dashboard else self._fb_conns).append(conn)
            if dashboard:
                conn.settimeout(0.1)
                th = threading.Thread(target=self._serve_dashboard, args=(conn,), daemon=True,
                                      name=f"sim-{self.host}-dash")
                th.start()
                self._threads.append(th)
            else:
                conn.settimeout(0.5)  # a client that stops reading is dropped, not waited for

    def _serve_dashboard(self, conn: socket.socket) -> None:
        framer = RequestFramer()
        try:
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except socket.timeout:
                    continue
                if not data:
                    break
                try:
                    requests = framer.feed(data)
                except DobotProtocolError:
                    requests = ["?"]
                for text in requests:
                    reply = self.handle(text)
                    conn.sendall(reply.encode("ascii", "replace"))
                    if self.on_request is not None:
                        self.on_request(text, reply)
        except OSError:
            pass
        finally:
            with self._lock:
                if conn in self._dash_conns:
                    self._dash_conns.remove(conn)
                if not self._stop.is_set():
                    self._state.halt()  # the link is the operator's: losing it stops the arm
            conn.close()

    def _tick_loop(self) -> None:
        last = next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                self._step(min(now - last, 0.1))
                packet = pack_feedback(self._state.feedback(time.monotonic() - self._t0))
                q, tool_do, conns = self._state.q.copy(), self._state.tool_do, list(self._fb_conns)
            last = now
            for c in conns:
                try:
                    c.sendall(packet)
                except OSError:
                    with self._lock:
                        if c in self._fb_conns:
                            self._fb_conns.remove(c)
                    c.close()
            if self.on_step is not None:
                try:
                    self.on_step(now - self._t0, q, tool_do)
                except Exception as e:  # a broken hook must not stop the controller
                    self.last_hook_error = e
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -self.period_s:
                next_t = time.monotonic()


def start_on_free_loopback(first: int = 2, last: int = 249, **kwargs) -> SimController:
    """A started SimController on the first free address 127.0.1.k (k = first..last) at the fixed ports.

    127.0.0.x is left to tests. Raises OSError naming the last error when every address is taken.
    """
    error: OSError | None = None
    for k in range(first, last + 1):
        sim = SimController(host=f"127.0.1.{k}", **kwargs)
        try:
            return sim.start()
        except OSError as e:
            error = e
    raise OSError(f"no free loopback address 127.0.1.{first}..{last} for a simulated controller ({error})")


def robot_sim_main(host: str, dashboard_port: int, feedback_port: int) -> int:
    """Serve a simulated Nova 2 controller until Ctrl-C, printing each request and reply."""

    def show(text: str, reply: str) -> None:
        print(f"  {text}  ->  {reply}", flush=True)

    try:
        sim = SimController(host, dashboard_port, feedback_port, on_request=show).start()
    except OSError as e:
        print(f"robot-sim: cannot listen on {host}:{dashboard_port}/{feedback_port}: {e}")
        return 1
    print(f"Dobot Nova 2 simulator (firmware V4 protocol): dashboard {host}:{dashboard_port}, "
          f"feedback {host}:{feedback_port} every {sim.period_s * 1000:.0f} ms. Ctrl-C to stop.", flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("robot-sim: stopping")
    finally:
        sim.stop()
    return 0
