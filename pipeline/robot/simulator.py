"""A simulated Dobot Nova 2 controller (firmware V4) serving the real TCP/IP protocol.

`SimController` listens on the dashboard port (29999, every command) and the feedback port (30004, one
1440-byte packet every `period_s`, each in one `sendall`). It keeps a small controller state machine
(power, enable, alarms, e-stop, pause), a queue of motions with queue ids and the joint state, moved at
the published joint speed (135 deg/s) scaled by SpeedFactor and `v`. Poses on the wire are the flange
pose (tool 0). Several instances run side by side on 127.0.0.2, 127.0.0.3, ... with the fixed ports.

Simplifications: constant-velocity joint profiles (no acceleration phase; `a`, `cp`, `aheadtime`,
`gain` are checked for range and otherwise ignored); user/tool frames other than 0 are identity;
PowerOn is immediate.

The argument checks of the commands live in `_sim_args`, the motion model (queued commands, joint paths,
MovL sampling) in `_sim_motion`; this module keeps the controller, its servers and `robot_sim_main`.
"""

from __future__ import annotations

import collections
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ._sim_args import (
    MOV_OPTS,
    MOVL_OPTS,
    SERVO_OPTS,
    CmdError,
    check_no_args,
    format_values,
    parse_io,
    parse_options,
    parse_positional,
    parse_target,
)
from ._sim_motion import MotionAlarm, MotionSegment, QueuedCommand, joint_segment, movl_segment
from .frames import T_to_dobot_pose, dobot_pose_to_T
from .protocol import (
    ALARM_ESTOP,
    ALARM_IK_OUT_OF_RANGE,
    ALARM_SOFTWARE_ESTOP,
    DASHBOARD_PORT,
    FEEDBACK_PORT,
    MAX_REPLY_BYTES,
    DobotProtocolError,
    Feedback,
    Request,
    RequestFramer,
    RobotMode,
    joint_limit_alarm,
    overspeed_alarm,
    pack_feedback,
    parse_request,
)

HOME_Q_RAD = np.array([0.0, 0.4684, -1.3719, 0.0, 1.7695, 0.0])  # SRDF home
MAX_QUEUE = 4096
_ALWAYS = frozenset({"robotmode", "geterrorid", "emergencystop", "stop"})
_IN_ALARM = _ALWAYS | {"clearerror"}
_POWERED_OFF = _IN_ALARM | {"poweron", "getangle", "getpose", "getcurrentcommandid", "gettooldo"}
StepHook = Callable[[float, np.ndarray, int], None]


@dataclass(frozen=True, eq=False)
class SimSnapshot:
    """A consistent copy of the simulated controller's state (SI units)."""

    t: float  # s since start()
    q_rad: np.ndarray  # (6,)
    qd_rad_s: np.ndarray  # (6,)
    robot_mode: int
    powered: bool
    enabled: bool
    estop: bool
    paused: bool
    speed_factor: int
    current_command_id: int
    queue_length: int
    moving: bool
    tool_do: int  # bit0 = tool DO1
    digital_outputs: int  # bit0 = DO1
    alarms: tuple[int, ...]


class SimController:
    """A Dobot V4 controller on loopback: `with SimController("127.0.0.2") as sim: ...`."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        dashboard_port: int = DASHBOARD_PORT,
        feedback_port: int = FEEDBACK_PORT,
        period_s: float = 0.008,
        model=None,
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
        from . import model as model_mod

        self.host, self.dashboard_port, self.feedback_port = host, int(dashboard_port), int(feedback_port)
        self.period_s = float(period_s)
        self.model = model if model is not None else model_mod.Nova2Model(T_flange_tcp=np.eye(4))
        self.q_min, self.q_max = np.asarray(model_mod.Q_MIN, float), np.asarray(model_mod.Q_MAX, float)
        self.qd_max = np.asarray(model_mod.QD_MAX, float)
        self.tcp_speed_max = float(getattr(model_mod, "TCP_SPEED_MAX", 1.6))
        probe = np.zeros(6)
        self._T_flange_tcp = np.linalg.inv(self.model.fk_flange(probe)) @ self.model.fk(probe)
        self.on_request = on_request
        self.on_step: StepHook | None = None
        self.last_hook_error: BaseException | None = None

        self._lock = threading.RLock()
        self._q = np.asarray(q0_rad, dtype=np.float64).reshape(6).copy()
        self._qd = np.zeros(6)
        self._powered, self._enabled, self._estop, self._paused = bool(powered), False, False, False
        self._speed_factor = 100
        self._queue: collections.deque[QueuedCommand] = collections.deque()
        self._active: MotionSegment | None = None
        self._next_id = 0
        self._current_id = 0
        self._tool_do = 0
        self._do = 0
        self._alarms: list[int] = []
        self._received: list[tuple[float, str]] = []

        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._dash_conns: list[socket.socket] = []
        self._fb_conns: list[socket.socket] = []
        self._t0 = time.monotonic()
        self._wall0 = time.time()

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
        self._t0, self._wall0 = time.monotonic(), time.time()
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
        with self._lock:
            return SimSnapshot(
                t=time.monotonic() - self._t0, q_rad=self._q.copy(), qd_rad_s=self._qd.copy(),
                robot_mode=int(self._mode()), powered=self._powered, enabled=self._enabled,
                estop=self._estop, paused=self._paused, speed_factor=self._speed_factor,
                current_command_id=self._current_id, queue_length=len(self._queue),
                moving=self._active is not None, tool_do=self._tool_do, digital_outputs=self._do,
                alarms=tuple(self._alarms),
            )

    def received(self) -> tuple[tuple[float, str], ...]:
        """Every request received so far as (seconds since start(), text)."""
        with self._lock:
            return tuple(self._received)

    def set_joints(self, q_rad) -> None:
        """Place the arm at `q_rad` (6,), halting any motion (for tests and scripted scenes)."""
        with self._lock:
            self._halt()
            self._q = np.asarray(q_rad, dtype=np.float64).reshape(6).copy()

    # -- state machine (all under self._lock) ----------------------------------------------------

    def _mode(self) -> RobotMode:
        if self._alarms or self._estop:
            return RobotMode.ERROR
        if not self._powered:
            return RobotMode.POWEROFF
        if not self._enabled:
            return RobotMode.DISABLED
        busy = self._active is not None or bool(self._queue)
        if busy and self._paused:
            return RobotMode.PAUSE
        return RobotMode.RUNNING if busy else RobotMode.ENABLE

    def _halt(self) -> None:
        self._queue.clear()
        self._active = None
        self._paused = False
        self._qd = np.zeros(6)

    def _alarm(self, *ids: int) -> None:
        for a in ids:
            if a not in self._alarms:
                self._alarms.append(int(a))
        self._halt()
        self._enabled = False

    def _limit_alarm(self, q: np.ndarray) -> int | None:
        for j in range(6):
            if q[j] > self.q_max[j] + 1e-9:
                return joint_limit_alarm(j, True)
            if q[j] < self.q_min[j] - 1e-9:
                return joint_limit_alarm(j, False)
        return None

    def _ik_flange(self, T_flange: np.ndarray, seed: np.ndarray):
        return self.model.ik(T_flange @ self._T_flange_tcp, seed)

    def _scale(self, v: float) -> float:
        return self._speed_factor / 100.0 * v / 100.0

    def _joint_segment(self, cid: int, q1: np.ndarray, duration: float) -> None:
        self._active = joint_segment(cid, self._q, q1, duration)

    def _begin(self, cmd: QueuedCommand) -> None:
        """Start executing a queued command (or raise the alarm it causes)."""
        self._current_id = cmd.id
        if cmd.kind == "tooldo":
            i, s = cmd.io
            self._tool_do = (self._tool_do & ~(1 << (i - 1))) | (s << (i - 1))
            return
        if cmd.kind == "do":
            i, s = cmd.io
            self._do = (self._do & ~(1 << (i - 1))) | (s << (i - 1))
            return
        if cmd.kind == "movl":
            self._begin_movl(cmd)
            return
        q1 = cmd.q
        if cmd.kind == "movj_pose":
            r = self._ik_flange(cmd.T, self._q)
            if not r.reachable:
                self._alarm(ALARM_IK_OUT_OF_RANGE)
                return
            q1 = np.asarray(r.q, dtype=np.float64)
        bad = self._limit_alarm(q1)
        if bad is not None:
            self._alarm(bad)
            return
        dq = np.abs(q1 - self._q)
        if cmd.kind == "servoj":
            over = np.flatnonzero(dq / cmd.t > self.qd_max * (1 + 1e-9))
            if len(over):
                self._alarm(overspeed_alarm(int(over[0])))
                return
            self._joint_segment(cmd.id, q1, cmd.t)
            return
        self._joint_segment(cmd.id, q1, float(np.max(dq / (self.qd_max * self._scale(cmd.v)))))

    def _begin_movl(self, cmd: QueuedCommand) -> None:
        lin = cmd.speed_m_s if cmd.speed_m_s is not None else self.tcp_speed_max * self._scale(cmd.v)
        rot = self.qd_max[0] * (cmd.v / 100.0 if cmd.speed_m_s is not None else self._scale(cmd.v))
        try:
            self._active = movl_segment(cmd.id, self._q, self.model.fk_flange(self._q), cmd.T, self._ik_flange,
                                        self._limit_alarm, lin, rot, self.qd_max)
        except MotionAlarm as e:
            self._alarm(e.alarm)

    def _step(self, dt: float) -> None:
        """Advance the motion queue by dt seconds."""
        q_before = self._q.copy()
        remaining = dt
        while self._enabled and not self._paused:
            if self._active is None:
                if not self._queue:
                    break
                self._begin(self._queue.popleft())
                continue
            seg = self._active
            use = min(seg.duration - seg.elapsed, remaining)
            seg.elapsed += use
            remaining -= use
            if seg.elapsed >= seg.duration - 1e-12:
                self._q, self._active = seg.qs[-1].copy(), None
                continue
            self._q = seg.at(seg.elapsed)
            break
        self._qd = (self._q - q_before) / dt if dt > 0 else np.zeros(6)

    def _feedback(self) -> Feedback:
        q_deg = np.rad2deg(self._q)
        q_target = self._active.qs[-1] if self._active is not None else self._q
        mode = self._mode()
        moving = self._active is not None and not self._paused
        safety = 0xFF & ~((0b1000001 if self._estop else 0) | (0b10000 if moving else 0))
        return Feedback(
            robot_mode=int(mode),
            q_actual=tuple(q_deg.tolist()),
            q_target=tuple(np.rad2deg(q_target).tolist()),
            qd_actual=tuple(np.rad2deg(self._qd).tolist()),
            tool_vector_actual=tuple(T_to_dobot_pose(self.model.fk_flange(self._q)).tolist()),
            tool_vector_target=tuple(T_to_dobot_pose(self.model.fk_flange(q_target)).tolist()),
            current_command_id=self._current_id,
            digital_outputs=self._do,
            speed_scaling=float(self._speed_factor),
            timestamp=int(time.time() * 1000),
            run_time=int((time.monotonic() - self._t0) * 1000),
            enable_status=int(self._enabled),
            running_status=int(moving),
            error_status=int(mode == RobotMode.ERROR),
            safety_state=safety,
        )

    # -- commands --------------------------------------------------------------------------------

    def handle(self, text: str) -> str:
        """Answer one request text with its reply line `ErrorID,{values},echo;` (under 1024 bytes)."""
        with self._lock:
            self._received.append((time.monotonic() - self._t0, text))
        try:
            req = parse_request(text)
            handler = getattr(self, f"_cmd_{req.key}", None)
        except DobotProtocolError:
            req, handler = None, None
        if handler is None:
            return self._reply(-10000, (), text)
        with self._lock:
            code = self._gate(req.key)
            if code:
                return self._reply(code, (), req.text)
            try:
                values = handler(req) or ()
            except CmdError as e:
                return self._reply(e.code, (), req.text)
        return self._reply(0, values, req.text)

    @staticmethod
    def _reply(code: int, values, echo: str) -> str:
        out = f"{code},{{{','.join(values)}}},{echo};"
        if len(out.encode("ascii", "replace")) >= MAX_REPLY_BYTES:
            out = f"{code},{{{','.join(values)}}},{echo.split('(', 1)[0][:64]}(...);"
        return out

    def _gate(self, key: str) -> int:
        if self._estop and key not in _ALWAYS:
            return -3
        if self._alarms and key not in _IN_ALARM:
            return -2
        if not self._powered and key not in _POWERED_OFF:
            return -4
        return 0

    def _enqueue(self, cmd: QueuedCommand) -> tuple[str]:
        if not self._enabled or len(self._queue) >= MAX_QUEUE:
            raise CmdError(-1)
        self._next_id += 1
        cmd.id = self._next_id
        self._queue.append(cmd)
        return (str(cmd.id),)

    def _cmd_enablerobot(self, req: Request):
        if req.kwargs:
            raise CmdError(-20000)
        parse_positional(req, (0, 1, 4, 5), [(0.0, 2.0, False), None, None, None, (0, 1, True)])
        self._enabled = True
        self._paused = False

    def _cmd_disablerobot(self, req: Request):
        check_no_args(req)
        self._halt()
        self._enabled = False

    def _cmd_clearerror(self, req: Request):
        check_no_args(req)
        self._alarms.clear()

    def _cmd_poweron(self, req: Request):
        check_no_args(req)
        self._powered = True

    def _cmd_speedfactor(self, req: Request):
        if req.kwargs:
            raise CmdError(-20000)
        (v,) = parse_positional(req, (1,), [(1, 100, True)])
        self._speed_factor = int(v)

    def _cmd_movj(self, req: Request):
        key, vals = parse_target(req)
        opts = parse_options(req, MOV_OPTS, skip=("joint", "pose"))
        v = opts.get("v", 100.0)
        if key == "joint":
            return self._enqueue(QueuedCommand(0, "movj_joint", q=np.deg2rad(vals), v=v))
        return self._enqueue(QueuedCommand(0, "movj_pose", T=dobot_pose_to_T(vals), v=v))

    def _cmd_movl(self, req: Request):
        key, vals = parse_target(req)
        opts = parse_options(req, MOVL_OPTS, skip=("joint", "pose"))
        T = dobot_pose_to_T(vals) if key == "pose" else self.model.fk_flange(np.deg2rad(vals))
        speed = opts["speed"] / 1000.0 if "speed" in opts else None
        return self._enqueue(QueuedCommand(0, "movl", T=T, v=opts.get("v", 100.0), speed_m_s=speed))

    def _cmd_servoj(self, req: Request):
        q = parse_positional(req, (6,), [None] * 6)
        opts = parse_options(req, SERVO_OPTS)
        return self._enqueue(QueuedCommand(0, "servoj", q=np.deg2rad(q), t=opts.get("t", 0.1)))

    def _cmd_getangle(self, req: Request):
        check_no_args(req)
        return format_values(np.rad2deg(self._q))

    def _cmd_getpose(self, req: Request):
        kw = req.kw()
        if req.args or (kw and set(kw) != {"user", "tool"}):
            raise CmdError(-20000)
        parse_options(req, MOV_OPTS[:2])
        return format_values(T_to_dobot_pose(self.model.fk_flange(self._q)))

    def _cmd_robotmode(self, req: Request):
        check_no_args(req)
        return (str(int(self._mode())),)

    def _cmd_geterrorid(self, req: Request):
        check_no_args(req)
        return ("[[" + ",".join(str(a) for a in self._alarms) + "],[],[],[],[],[],[]]",)

    def _cmd_getcurrentcommandid(self, req: Request):
        check_no_args(req)
        return (str(self._current_id),)

    def _cmd_stop(self, req: Request):
        check_no_args(req)
        self._halt()

    def _cmd_pause(self, req: Request):
        check_no_args(req)
        if self._active is not None or self._queue:
            self._paused = True

    def _cmd_continue(self, req: Request):
        check_no_args(req)
        self._paused = False

    def _cmd_emergencystop(self, req: Request):
        if req.kwargs:
            raise CmdError(-20000)
        (on,) = parse_positional(req, (1,), [(0, 1, True)])
        if on:
            self._estop = True
            self._alarm(ALARM_ESTOP, ALARM_SOFTWARE_ESTOP)
        else:
            self._estop = False

    def _cmd_tooldo(self, req: Request):
        return self._enqueue(QueuedCommand(0, "tooldo", io=parse_io(req, 2)))

    def _cmd_tooldoinstant(self, req: Request):
        i, s = parse_io(req, 2)
        self._tool_do = (self._tool_do & ~(1 << (i - 1))) | (s << (i - 1))

    def _cmd_gettooldo(self, req: Request):
        if req.kwargs:
            raise CmdError(-20000)
        (i,) = parse_positional(req, (1,), [(1, 2, True)])
        return (str((self._tool_do >> (int(i) - 1)) & 1),)

    def _cmd_do(self, req: Request):
        return self._enqueue(QueuedCommand(0, "do", io=parse_io(req, 16)))

    def _cmd_doinstant(self, req: Request):
        i, s = parse_io(req, 16)
        self._do = (self._do & ~(1 << (i - 1))) | (s << (i - 1))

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
                    self._halt()  # the link is the operator's: losing it stops the arm
            conn.close()

    def _tick_loop(self) -> None:
        last = next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                self._step(min(now - last, 0.1))
                packet = pack_feedback(self._feedback())
                q, tool_do, conns = self._q.copy(), self._tool_do, list(self._fb_conns)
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
