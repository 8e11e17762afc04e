"""Client for a Dobot controller (firmware V4) over TCP/IP: dashboard commands on 29999, the 8 ms
feedback stream on 30004.

Every socket operation has a timeout, every non-zero ErrorID is raised, and garbage or silence from
the controller becomes a clear exception naming the host, port and command, never a hang. Helpers
take and return wire units (degrees, mm), as their argument names say; convert with
`pipeline.robot.frames`.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np

from pipeline.robot.codes import RobotMode, alarm_meaning, error_meaning
from pipeline.robot.feedback import FEEDBACK_PORT, FEEDBACK_SIZE, Feedback, find_packet_start, parse_feedback
from pipeline.robot.protocol import (
    DASHBOARD_PORT,
    DobotNotTcpMode,
    DobotProtocolError,
    Reply,
    format_request,
    parse_reply,
    parse_request,
)

_MAX_REPLY_BUFFER = 65536


class DobotError(RuntimeError):
    """The controller answered a command with a non-zero ErrorID."""

    def __init__(self, code: int, meaning: str, command: str):
        super().__init__(f"{command} -> ErrorID {code}: {meaning}")
        self.code = int(code)
        self.meaning = meaning
        self.command = command


class DobotAlarm(DobotError):
    """The arm went into the error state (RobotMode 9) while waiting; `alarms` are the GetErrorID ids."""

    def __init__(self, alarms: tuple[int, ...], command: str):
        text = ", ".join(f"{a} ({alarm_meaning(a)})" for a in alarms) or "no alarm id reported"
        DobotError.__init__(self, -2, f"robot in alarm state: {text}", command)
        self.alarms = tuple(alarms)


class DobotTimeout(TimeoutError):
    """No (complete) answer from the controller within the time-out."""


class DobotConnectionError(ConnectionError):
    """Could not connect, or the controller closed the connection."""


def _fmt_joints(q_deg) -> list[float]:
    q = np.asarray(q_deg, dtype=np.float64).reshape(-1)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise ValueError(f"expected 6 finite joint angles in degrees, got {q_deg!r}")
    return [float(v) for v in q]


def _fmt_pose(pose_mm_deg) -> list[float]:
    p = np.asarray(pose_mm_deg, dtype=np.float64).reshape(-1)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise ValueError(f"expected a pose (x, y, z mm, rx, ry, rz deg), got {pose_mm_deg!r}")
    return [float(v) for v in p]


def _options(**kw) -> dict:
    return {k: v for k, v in kw.items() if v is not None}


class DobotClient:
    """One controller: `with DobotClient("192.168.5.1") as c: c.enable(); c.wait_done(c.movj_joint(q))`."""

    def __init__(
        self,
        host: str,
        dashboard_port: int = DASHBOARD_PORT,
        feedback_port: int = FEEDBACK_PORT,
        timeout_s: float = 2.0,
    ):
        self.host = host
        self.dashboard_port = int(dashboard_port)
        self.feedback_port = int(feedback_port)
        self.timeout_s = float(timeout_s)
        self._dash: socket.socket | None = None
        self._fb_sock: socket.socket | None = None
        self._fb_thread: threading.Thread | None = None
        self._fb_stop = threading.Event()
        self._fb_lock = threading.Lock()
        self._fb_latest: Feedback | None = None
        self._fb_time = 0.0
        self._fb_error: str | None = None
        self._fb_count = 0
        self._send_lock = threading.Lock()

    # -- lifecycle -----------------------------------------------------------------------------

    def _open(self, port: int) -> socket.socket:
        try:
            s = socket.create_connection((self.host, port), timeout=self.timeout_s)
        except socket.timeout as e:
            raise DobotTimeout(f"connecting to {self.host}:{port} timed out after {self.timeout_s} s") from e
        except OSError as e:
            raise DobotConnectionError(f"cannot connect to {self.host}:{port}: {e}") from e
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(self.timeout_s)
        return s

    def connect(self, feedback: bool = True) -> DobotClient:
        """Open the dashboard connection and (if `feedback`) the feedback stream and its reader."""
        if self._dash is None:
            self._dash = self._open(self.dashboard_port)
        if feedback and self._fb_sock is None:
            try:
                self._fb_sock = self._open(self.feedback_port)
            except Exception:
                self.close()
                raise
            self._fb_stop.clear()
            self._fb_thread = threading.Thread(
                target=self._feedback_loop, name=f"dobot-feedback-{self.host}", daemon=True
            )
            self._fb_thread.start()
        return self

    def close(self) -> None:
        """Close both connections and stop the reader (the controller halts motion on a drop)."""
        self._fb_stop.set()
        for s in (self._dash, self._fb_sock):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
        self._dash = self._fb_sock = None
        if self._fb_thread is not None and self._fb_thread is not threading.current_thread():
            self._fb_thread.join(timeout=2.0)
        self._fb_thread = None

    def __enter__(self) -> DobotClient:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- dashboard -----------------------------------------------------------------------------

    def _where(self, command: str) -> str:
        return f"{self.host}:{self.dashboard_port} ({command})"

    def send_raw(self, command: str) -> Reply:
        """Send one request and return its parsed reply without checking the ErrorID."""
        if self._dash is None:
            raise DobotConnectionError(f"not connected to {self._where(command)}: call connect() first")
        with self._send_lock:
            try:
                self._dash.sendall(command.encode("ascii"))
            except OSError as e:
                raise DobotConnectionError(f"sending to {self._where(command)} failed: {e}") from e
            buf = b""
            deadline = time.monotonic() + self.timeout_s
            while b";" not in buf:
                if buf.lstrip().startswith(b"Control Mode Is Not Tcp"):
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DobotTimeout(
                        f"no complete reply from {self._where(command)} within {self.timeout_s} s"
                        + (f"; got {buf[:200]!r} without the closing ';'" if buf else "")
                    )
                self._dash.settimeout(remaining)
                try:
                    chunk = self._dash.recv(1024)
                except socket.timeout:
                    continue
                except OSError as e:
                    raise DobotConnectionError(f"receiving from {self._where(command)} failed: {e}") from e
                if not chunk:
                    raise DobotConnectionError(
                        f"{self._where(command)} closed the connection"
                        + (f" after sending {buf[:200]!r}" if buf else " without replying")
                    )
                buf += chunk
                if len(buf) > _MAX_REPLY_BUFFER:
                    raise DobotProtocolError(f"{self._where(command)} sent {len(buf)} bytes without a ';'")
            text = buf.split(b";", 1)[0] + b";" if b";" in buf else buf
        try:
            reply = parse_reply(text)
        except DobotNotTcpMode as e:
            raise DobotNotTcpMode(f"{self._where(command)}: {e}") from None
        except DobotProtocolError as e:
            raise DobotProtocolError(f"garbage from {self._where(command)}: {e}") from None
        self._check_echo(reply, command)
        return reply

    def _check_echo(self, reply: Reply, command: str) -> None:
        try:
            echoed = parse_request(reply.echo).key
        except DobotProtocolError:
            return  # the controller may truncate a long echo
        sent = command.split("(", 1)[0].strip().lower()
        if echoed != sent:
            raise DobotProtocolError(
                f"reply out of step from {self._where(command)}: it answers {reply.echo!r}"
            )

    def send(self, command: str) -> Reply:
        """Send one request; raise DobotError on a non-zero ErrorID."""
        reply = self.send_raw(command)
        if reply.error_id != 0:
            raise DobotError(reply.error_id, error_meaning(reply.error_id), command)
        return reply

    def call(self, name: str, *args, **kw) -> Reply:
        """`send(format_request(name, *args, **kw))`."""
        return self.send(format_request(name, *args, **kw))

    def _queue_id(self, reply: Reply, command: str) -> int:
        try:
            return reply.ints()[0]
        except (IndexError, DobotProtocolError) as e:
            raise DobotProtocolError(f"no queue id in reply {reply!r} from {self._where(command)}") from e

    # -- typed helpers -------------------------------------------------------------------------

    def enable(self, load_kg: float | None = None, center_m=None, check: bool | None = None) -> None:
        """EnableRobot(), EnableRobot(load) or EnableRobot(load,cx,cy,cz[,isCheck]); center in metres."""
        args: list = []
        if load_kg is not None:
            args.append(float(load_kg))
            if center_m is not None:
                args += [float(v) * 1000.0 for v in np.asarray(center_m, dtype=float).reshape(3)]
                if check is not None:
                    args.append(int(bool(check)))
        self.call("EnableRobot", *args)

    def disable(self) -> None:
        """DisableRobot()."""
        self.call("DisableRobot")

    def clear_error(self) -> None:
        """ClearError(): clear the controller's alarms."""
        self.call("ClearError")

    def power_on(self) -> None:
        """PowerOn()."""
        self.call("PowerOn")

    def speed_factor(self, ratio_percent: int) -> None:
        """Global speed ratio, 1..100 %."""
        self.call("SpeedFactor", int(ratio_percent))

    def movj_joint(self, q_deg, v: int | None = None, a: int | None = None, cp: int | None = None) -> int:
        """Queue a joint move to `q_deg`; returns the queue id for `wait_done`."""
        cmd = format_request("MovJ", joint=_fmt_joints(q_deg), **_options(a=a, v=v, cp=cp))
        return self._queue_id(self.send(cmd), cmd)

    def movj_pose(
        self, pose_mm_deg, v: int | None = None, a: int | None = None, cp: int | None = None,
        user: int | None = None, tool: int | None = None,
    ) -> int:
        """Queue a joint-interpolated move to a flange pose (x, y, z mm, rx, ry, rz deg)."""
        opts = _options(user=user, tool=tool, a=a, v=v, cp=cp)
        cmd = format_request("MovJ", pose=_fmt_pose(pose_mm_deg), **opts)
        return self._queue_id(self.send(cmd), cmd)

    def movl(
        self, pose_mm_deg, v: int | None = None, a: int | None = None, speed_mm_s: float | None = None,
        cp: int | None = None, user: int | None = None, tool: int | None = None,
    ) -> int:
        """Queue a straight-line move; `speed_mm_s` (absolute) overrides `v` and SpeedFactor."""
        speed = None if speed_mm_s is None else int(round(speed_mm_s))
        opts = _options(user=user, tool=tool, a=a, v=v, speed=speed, cp=cp)
        cmd = format_request("MovL", pose=_fmt_pose(pose_mm_deg), **opts)
        return self._queue_id(self.send(cmd), cmd)

    def servoj(
        self, q_deg, t: float = 0.03, aheadtime: float | None = None, gain: float | None = None
    ) -> int:
        """Queue a servo step to `q_deg` reached in `t` seconds (stream at about 30 ms)."""
        opts = _options(t=float(t), aheadtime=None if aheadtime is None else float(aheadtime),
                        gain=None if gain is None else float(gain))
        cmd = format_request("ServoJ", *_fmt_joints(q_deg), **opts)
        return self._queue_id(self.send(cmd), cmd)

    def get_angle(self) -> np.ndarray:
        """Actual joint angles, degrees, shape (6,)."""
        return self._six("GetAngle()")

    def get_pose(self) -> np.ndarray:
        """Actual flange pose (x, y, z mm, rx, ry, rz deg) in user 0 / tool 0, shape (6,)."""
        return self._six("GetPose()")

    def _six(self, cmd: str) -> np.ndarray:
        vals = self.send(cmd).floats()
        if len(vals) != 6:
            raise DobotProtocolError(f"expected 6 values from {self._where(cmd)}, got {vals!r}")
        return np.array(vals)

    def robot_mode(self) -> int:
        """RobotMode() on the dashboard (a `pipeline.robot.codes.RobotMode` value)."""
        return self.send("RobotMode()").ints()[0]

    def get_current_command_id(self) -> int:
        """GetCurrentCommandID(): the queue id of the command being executed."""
        return self.send("GetCurrentCommandID()").ints()[0]

    def get_error_id(self) -> tuple[tuple[int, ...], ...]:
        """Active alarm ids: (controller, J1, ..., J6), parsed from the 7-list form (a flat list, the
        G4.6 form, is returned as the controller entry)."""
        cmd = "GetErrorID()"
        reply = self.send(cmd)
        text = ",".join(reply.values)
        try:
            data = json.loads(text) if text else []
        except json.JSONDecodeError as e:
            raise DobotProtocolError(f"cannot parse {text!r} from {self._where(cmd)}") from e
        if not isinstance(data, list):
            raise DobotProtocolError(f"expected a list from {self._where(cmd)}, got {text!r}")
        if data and not isinstance(data[0], list):
            data = [data]
        return tuple(tuple(int(a) for a in group) for group in data)

    def alarms(self) -> tuple[int, ...]:
        """All active alarm ids, flattened."""
        return tuple(a for group in self.get_error_id() for a in group)

    def stop(self) -> None:
        """Stop(): halt the arm and clear the motion queue."""
        self.call("Stop")

    def pause(self) -> None:
        """Pause() the motion queue."""
        self.call("Pause")

    def continue_(self) -> None:
        """Continue() a paused motion queue."""
        self.call("Continue")

    def emergency_stop(self, on: bool) -> None:
        """Press (`on=True`) or release the software emergency stop."""
        self.call("EmergencyStop", int(bool(on)))

    def tool_do(self, index: int, on: bool) -> int:
        """Queued tool digital output (runs after the preceding motions); returns the queue id."""
        cmd = format_request("ToolDO", int(index), int(bool(on)))
        return self._queue_id(self.send(cmd), cmd)

    def tool_do_instant(self, index: int, on: bool) -> None:
        """Set tool digital output `index` now, outside the motion queue."""
        self.call("ToolDOInstant", int(index), int(bool(on)))

    def get_tool_do(self, index: int) -> int:
        """State (0/1) of tool digital output `index`."""
        return self.call("GetToolDO", int(index)).ints()[0]

    # -- feedback ------------------------------------------------------------------------------

    def _feedback_loop(self) -> None:
        sock = self._fb_sock
        buf = b""
        while not self._fb_stop.is_set() and sock is not None:
            try:
                chunk = sock.recv(65536)
            except socket.timeout:
                where = f"{self.host}:{self.feedback_port}"
                self._set_fb_error(f"no feedback bytes from {where} for {self.timeout_s} s")
                continue
            except OSError as e:
                if not self._fb_stop.is_set():
                    self._set_fb_error(f"feedback connection {self.host}:{self.feedback_port} failed: {e}")
                return
            if not chunk:
                self._set_fb_error(f"{self.host}:{self.feedback_port} closed the feedback connection")
                return
            buf += chunk
            while len(buf) >= FEEDBACK_SIZE:
                packet, rest = buf[:FEEDBACK_SIZE], buf[FEEDBACK_SIZE:]
                try:
                    fb = parse_feedback(packet)
                except DobotProtocolError as e:
                    self._set_fb_error(f"bad feedback packet from {self.host}:{self.feedback_port}: {e}")
                    start = find_packet_start(buf[1:])
                    buf = b"" if start < 0 else buf[1 + start :]
                    continue
                buf = rest
                with self._fb_lock:
                    self._fb_latest, self._fb_time, self._fb_error = fb, time.monotonic(), None
                    self._fb_count += 1
            if len(buf) > 4 * FEEDBACK_SIZE:
                buf = buf[-FEEDBACK_SIZE:]

    def _set_fb_error(self, text: str) -> None:
        with self._fb_lock:
            self._fb_error = text

    @property
    def feedback_count(self) -> int:
        """Number of valid packets received so far."""
        with self._fb_lock:
            return self._fb_count

    def latest_feedback(self, max_age_s: float = 0.1) -> Feedback:
        """The newest valid packet; waits up to `max_age_s` for one, then raises DobotTimeout."""
        if self._fb_thread is None:
            raise DobotConnectionError(f"feedback from {self.host}:{self.feedback_port} is not connected")
        deadline = time.monotonic() + max(max_age_s, 0.0)
        while True:
            with self._fb_lock:
                fb, t, err = self._fb_latest, self._fb_time, self._fb_error
            now = time.monotonic()
            if fb is not None and now - t <= max_age_s:
                return fb
            if now >= deadline:
                age = "none received" if fb is None else f"newest is {now - t:.3f} s old"
                raise DobotTimeout(
                    f"no feedback from {self.host}:{self.feedback_port} within {max_age_s} s ({age})"
                    + (f": {err}" if err else "")
                )
            time.sleep(0.002)

    def wait_done(self, command_id: int, timeout_s: float = 30.0, max_age_s: float = 0.5) -> Feedback:
        """Wait until feedback shows CurrentCommandId == command_id and RobotMode == 5 (ENABLE).

        Only packets that arrive after the call are used. Raises DobotAlarm (with the GetErrorID
        alarms) if the arm is in RobotMode 9, DobotError if it is disabled or powered off meanwhile
        (both confirmed with RobotMode() on the dashboard, so a stale packet cannot trigger them),
        DobotTimeout after `timeout_s`.
        """
        what = f"wait_done({command_id})"
        deadline = time.monotonic() + timeout_s
        seen = self.feedback_count
        while True:
            fb = self.latest_feedback(max_age_s)
            count = self.feedback_count
            if count > seen:
                seen = count
                if fb.current_command_id == command_id and fb.robot_mode == RobotMode.ENABLE:
                    return fb
                if fb.robot_mode in (RobotMode.ERROR, RobotMode.DISABLED, RobotMode.POWEROFF):
                    mode = self.robot_mode()
                    if mode == RobotMode.ERROR:
                        raise DobotAlarm(self.alarms(), what)
                    if mode in (RobotMode.DISABLED, RobotMode.POWEROFF):
                        raise DobotError(-1, f"robot left the enabled state (RobotMode {mode})", what)
            if time.monotonic() > deadline:
                raise DobotTimeout(
                    f"{self.host}: command {command_id} not done after {timeout_s} s "
                    f"(CurrentCommandId {fb.current_command_id}, RobotMode {fb.robot_mode})"
                )
            time.sleep(0.002)
