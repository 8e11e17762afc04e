"""Dobot TCP/IP remote-control protocol, firmware V4 (Nova 2): text requests and replies, the
error / mode / alarm tables and the 1440-byte little-endian real-time feedback packet.

Everything here is pure: no sockets. Units are the wire's (mm, degrees); callers convert at the edge
(`pipeline.robot.frames`).
"""

from __future__ import annotations

import enum
import math
import re
from dataclasses import dataclass, fields

import numpy as np

DASHBOARD_PORT = 29999
FEEDBACK_PORT = 30004
FEEDBACK_SIZE = 1440
FEEDBACK_TEST_VALUE = 0x0123456789ABCDEF
MAX_REPLY_BYTES = 1024  # the vendor client reads a reply with one recv(1024)
NOT_TCP_MODE = "Control Mode Is Not Tcp"
NOVA2_ROBOT_TYPE = 101


class DobotProtocolError(ValueError):
    """Bytes from (or for) the controller that do not follow the protocol."""


class DobotNotTcpMode(DobotProtocolError):
    """The controller answered `Control Mode Is Not Tcp`: switch it to TCP mode (RequestControl())."""


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------


class RobotMode(enum.IntEnum):
    """RobotMode values of firmware V4 (G4.5 2.3). V3 differs for 8 and 11."""

    INIT = 1
    BRAKE_OPEN = 2
    POWEROFF = 3
    DISABLED = 4
    ENABLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    SINGLE_MOVE = 8
    ERROR = 9
    PAUSE = 10
    COLLISION = 11


ROBOT_MODES: dict[int, str] = {
    1: "INIT: initialising",
    2: "BRAKE_OPEN: brake released",
    3: "POWEROFF: powered off",
    4: "DISABLED: powered, not enabled",
    5: "ENABLE: enabled and idle",
    6: "BACKDRIVE: drag mode",
    7: "RUNNING: executing the TCP queue or a project",
    8: "SINGLE_MOVE: jog or RunTo",
    9: "ERROR: uncleared alarm",
    10: "PAUSE: paused",
    11: "COLLISION: collision detected",
}

ERROR_MEANINGS: dict[int, str] = {
    0: "no error",
    -1: "execution failed (received but not executed)",
    -2: "robot in alarm state: read GetErrorID(), then ClearError()",
    -3: "emergency stop pressed: release with EmergencyStop(0), then ClearError()",
    -4: "robot powered off: call PowerOn()",
    -5: "a script is running: stop it first",
    -6: "MoveJog axis does not match the coordtype",
    -7: "a script is paused",
    -8: "controller authorisation expired",
    -10000: "unknown command",
    -20000: "wrong number of parameters",
}

_PARAM_ERRORS = (
    (30000, "wrong type of required parameter"),
    (40000, "out-of-range required parameter"),
    (50000, "wrong type of optional parameter"),
    (60000, "out-of-range optional parameter"),
)


def error_meaning(code: int) -> str:
    """Human meaning of a reply ErrorID, decoding -3000X/-4000X/-5000X/-6000X (X = parameter index)."""
    code = int(code)
    if code in ERROR_MEANINGS:
        return ERROR_MEANINGS[code]
    for base, what in _PARAM_ERRORS:
        if -(base + 9999) <= code <= -(base + 1):
            return f"{what} {-code - base}"
    return f"undocumented ErrorID {code}"


def param_error(kind: str, index: int) -> int:
    """ErrorID for parameter `index` (1-based): kind is 'type', 'range', 'opt_type' or 'opt_range'."""
    base = {"type": 30000, "range": 40000, "opt_type": 50000, "opt_range": 60000}[kind]
    return -(base + int(index))


ALARM_SINGULARITY = 16
ALARM_IK_NO_SOLUTION = 17
ALARM_IK_OUT_OF_RANGE = 18
ALARM_ESTOP = 116
ALARM_COLLISION = 117
ALARM_SOFTWARE_ESTOP = 132
ALARM_USER_ESTOP = 133


def overspeed_alarm(joint: int) -> int:
    """Controller alarm id for overspeed of joint index `joint` (0..5): 48..53."""
    return 48 + int(joint)


def joint_limit_alarm(joint: int, positive: bool) -> int:
    """Controller alarm id for joint index `joint` (0..5) past its limit: 64..75.

    The published table only gives the range 64-75 for "joint +/- limit"; we take J1+ = 64,
    J1- = 65, J2+ = 66, ... J6- = 75.
    """
    return 64 + 2 * int(joint) + (0 if positive else 1)


ALARMS: dict[int, str] = {
    16: "singularity",
    17: "inverse kinematics: no solution",
    18: "inverse kinematics: target out of range (unreachable)",
    26: "singularity (wrist)",
    27: "singularity (elbow)",
    **{overspeed_alarm(j): f"J{j + 1} overspeed" for j in range(6)},
    **{joint_limit_alarm(j, True): f"J{j + 1} positive limit" for j in range(6)},
    **{joint_limit_alarm(j, False): f"J{j + 1} negative limit" for j in range(6)},
    116: "emergency stop",
    117: "collision detected",
    132: "software emergency stop",
    133: "user emergency stop",
}


def alarm_meaning(alarm_id: int) -> str:
    """Meaning of a controller alarm id from GetErrorID()."""
    return ALARMS.get(int(alarm_id), f"alarm {int(alarm_id)}")


# ---------------------------------------------------------------------------------------------
# Requests
# ---------------------------------------------------------------------------------------------

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_KW_RE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*=(.*)$", re.S)


def format_value(value) -> str:
    """One request argument: int as is, float with `{:f}` (6 decimals), a sequence as `{a,b,...}`,
    a string verbatim."""
    if isinstance(value, str):
        if any(c in value for c in "()"):
            raise ValueError(f"request argument {value!r} must not contain parentheses")
        return value
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise ValueError(f"request argument {value!r} is not finite")
        return f"{float(value):f}"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "{" + ",".join(format_value(v) for v in np.asarray(value).reshape(-1).tolist()) + "}"
    raise TypeError(f"cannot send a {type(value).__name__} as a Dobot argument: {value!r}")


def format_request(name: str, *args, **kw) -> str:
    """`Name(a1,a2,k1=v1,...)`, e.g. `format_request("MovJ", joint=[0, 0, 90.0, 0, -90, 0], v=50)`.

    Floats are written with `{:f}`, ints plainly, sequences in braces; keywords keep their order.
    """
    if not _NAME_RE.match(name):
        raise ValueError(f"not a Dobot command name: {name!r}")
    parts = [format_value(a) for a in args]
    parts += [f"{k}={format_value(v)}" for k, v in kw.items()]
    return f"{name}({','.join(parts)})"


def split_top_level(text: str, sep: str = ",") -> list[str]:
    """Split on `sep` outside (), {}, [] and double quotes. An empty text gives []."""
    if not text.strip():
        return []
    out, depth, quoted, start = [], 0, False, 0
    for i, c in enumerate(text):
        if c == '"':
            quoted = not quoted
        elif quoted:
            continue
        elif c in "({[":
            depth += 1
        elif c in ")}]":
            depth -= 1
        elif c == sep and depth == 0:
            out.append(text[start:i].strip())
            start = i + 1
    out.append(text[start:].strip())
    return out


@dataclass(frozen=True)
class Request:
    """One parsed request. `name` is as sent; `key` is its lower-case form (names are
    case-insensitive); args and kwargs are the raw argument texts, kwargs keys lower-cased."""

    name: str
    args: tuple[str, ...]
    kwargs: tuple[tuple[str, str], ...]
    text: str

    @property
    def key(self) -> str:
        return self.name.lower()

    def kw(self) -> dict[str, str]:
        return dict(self.kwargs)


def parse_request(text: str) -> Request:
    """Parse `Name(args)`; raises DobotProtocolError on anything else."""
    t = text.strip()
    m = re.match(r"^([A-Za-z_][A-Za-z0-9_]*)\s*\((.*)\)$", t, re.S)
    if not m:
        raise DobotProtocolError(f"not a Dobot request: {t[:120]!r}")
    args, kwargs = [], []
    for part in split_top_level(m.group(2)):
        km = _KW_RE.match(part)
        if km and not part.lstrip().startswith(("{", '"')):
            kwargs.append((km.group(1).lower(), km.group(2).strip()))
        else:
            args.append(part)
    return Request(m.group(1), tuple(args), tuple(kwargs), t)


def parse_number_list(text: str) -> tuple[float, ...]:
    """`{a,b,c}` (or `a,b,c`) -> floats; raises ValueError on anything non-numeric."""
    t = text.strip()
    if t.startswith("{") and t.endswith("}"):
        t = t[1:-1]
    vals = tuple(float(v) for v in split_top_level(t))
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"non-finite number in {text!r}")
    return vals


class RequestFramer:
    """Splits a request byte stream into requests at the `)` matching the first `(`.

    Requests carry no terminator; separators (spaces, newlines, `;`) between them are dropped. A
    `)` with no `(` before it closes a junk item, returned as is so the caller can answer it.
    """

    def __init__(self, max_pending: int = 65536):
        self._buf = ""
        self._max = int(max_pending)

    def feed(self, data: bytes | str) -> list[str]:
        """Add received bytes; return the complete requests now available, in order."""
        self._buf += data.decode("ascii", "replace") if isinstance(data, bytes) else data
        out, depth, start = [], 0, 0
        for i, c in enumerate(self._buf):
            if c == "(":
                depth += 1
            elif c == ")":
                depth = max(depth - 1, 0)
                if depth == 0:
                    item = self._buf[start : i + 1].strip(" \t\r\n;\x00")
                    if item:
                        out.append(item)
                    start = i + 1
        self._buf = self._buf[start:]
        if not self._buf.strip(" \t\r\n;\x00"):
            self._buf = ""
        if len(self._buf) > self._max:
            junk, self._buf = self._buf, ""
            raise DobotProtocolError(f"{len(junk)} bytes without a closing ')': {junk[:80]!r}")
        return out

    @property
    def pending(self) -> str:
        return self._buf


# ---------------------------------------------------------------------------------------------
# Replies
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reply:
    """`ErrorID,{v1,...},Name(args);` parsed: the values are the raw top-level texts in the braces."""

    error_id: int
    values: tuple[str, ...]
    echo: str

    @property
    def ok(self) -> bool:
        return self.error_id == 0

    def floats(self) -> tuple[float, ...]:
        """The values as floats (any float format)."""
        try:
            return tuple(float(v) for v in self.values)
        except ValueError as e:
            raise DobotProtocolError(f"non-numeric value in reply {self.values!r} to {self.echo!r}") from e

    def ints(self) -> tuple[int, ...]:
        """The values as ints (`5`, `5.0` and `5.000000` all give 5)."""
        return tuple(int(round(v)) for v in self.floats())


def format_reply(error_id: int, values, echo: str) -> str:
    """`ErrorID,{values},echo;` with each value formatted by `format_value` unless already a str."""
    vals = ",".join(v if isinstance(v, str) else format_value(v) for v in values)
    return f"{int(error_id)},{{{vals}}},{echo};"


def parse_reply(text: str | bytes) -> Reply:
    """Parse a controller reply; raises DobotNotTcpMode or DobotProtocolError on anything else."""
    if isinstance(text, bytes):
        text = text.decode("ascii", "replace")
    t = text.strip(" \t\r\n\x00")
    if t.startswith(NOT_TCP_MODE):
        raise DobotNotTcpMode(f"controller answered {t!r}: it is not in TCP mode (send RequestControl())")
    m = re.match(r"^(-?\d+)\s*,\s*\{", t)
    if not m:
        raise DobotProtocolError(f"not a Dobot reply: {t[:200]!r}")
    depth, end = 0, -1
    for i in range(m.end() - 1, len(t)):
        if t[i] in "{[":
            depth += 1
        elif t[i] in "}]":
            depth -= 1
            if depth == 0:
                end = i
                break
    if end < 0:
        raise DobotProtocolError(f"unterminated value braces in reply: {t[:200]!r}")
    rest = t[end + 1 :].lstrip()
    if rest and not rest.startswith(","):
        raise DobotProtocolError(f"expected ',' after the values in reply: {t[:200]!r}")
    echo = rest[1:].strip()
    if echo.endswith(";"):
        echo = echo[:-1].rstrip()
    return Reply(int(m.group(1)), tuple(split_top_level(t[m.end() : end])), echo)


# ---------------------------------------------------------------------------------------------
# Feedback packet (port 30004 every 8 ms, 30005 every 200 ms)
# ---------------------------------------------------------------------------------------------

_V6 = (np.float64, (6,))
_V4 = (np.float64, (4,))
# (name, numpy type, byte offset). Bytes are unsigned here (CRRobotType 160 reads as 160, not -96).
_FEEDBACK_FIELDS = [
    ("len", "<u2", 0),
    ("digital_inputs", "<u8", 8),
    ("digital_outputs", "<u8", 16),
    ("robot_mode", "<u8", 24),
    ("timestamp", "<u8", 32),
    ("run_time", "<u8", 40),
    ("test_value", "<u8", 48),
    ("speed_scaling", "<f8", 64),
    ("v_robot", "<f8", 88),
    ("i_robot", "<f8", 96),
    ("program_state", "<f8", 104),
    ("safety_io_in", "<u2", 112),
    ("safety_io_out", "<u2", 114),
    ("q_target", _V6, 192),
    ("qd_target", _V6, 240),
    ("qdd_target", _V6, 288),
    ("i_target", _V6, 336),
    ("m_target", _V6, 384),
    ("q_actual", _V6, 432),
    ("qd_actual", _V6, 480),
    ("i_actual", _V6, 528),
    ("actual_tcp_force", _V6, 576),
    ("tool_vector_actual", _V6, 624),
    ("tcp_speed_actual", _V6, 672),
    ("tcp_force", _V6, 720),
    ("tool_vector_target", _V6, 768),
    ("tcp_speed_target", _V6, 816),
    ("motor_temperatures", _V6, 864),
    ("joint_modes", _V6, 912),
    ("v_actual", _V6, 960),
    ("user", "u1", 1012),
    ("tool", "u1", 1013),
    ("run_queued_cmd", "u1", 1014),
    ("pause_cmd_flag", "u1", 1015),
    ("velocity_ratio", "u1", 1016),
    ("acceleration_ratio", "u1", 1017),
    ("xyz_velocity_ratio", "u1", 1019),
    ("r_velocity_ratio", "u1", 1020),
    ("xyz_acceleration_ratio", "u1", 1021),
    ("r_acceleration_ratio", "u1", 1022),
    ("brake_status", "u1", 1025),
    ("enable_status", "u1", 1026),
    ("drag_status", "u1", 1027),
    ("running_status", "u1", 1028),
    ("error_status", "u1", 1029),
    ("jog_status_cr", "u1", 1030),
    ("cr_robot_type", "u1", 1031),
    ("drag_button_signal", "u1", 1032),
    ("enable_button_signal", "u1", 1033),
    ("record_button_signal", "u1", 1034),
    ("reappear_button_signal", "u1", 1035),
    ("jaw_button_signal", "u1", 1036),
    ("six_force_online", "u1", 1037),
    ("collision_state", "u1", 1038),
    ("arm_approach_state", "u1", 1039),
    ("j4_approach_state", "u1", 1040),
    ("j5_approach_state", "u1", 1041),
    ("j6_approach_state", "u1", 1042),
    ("vibration_dis_z", "<f8", 1104),
    ("current_command_id", "<u8", 1112),
    ("m_actual", _V6, 1120),
    ("load", "<f8", 1168),
    ("center_x", "<f8", 1176),
    ("center_y", "<f8", 1184),
    ("center_z", "<f8", 1192),
    ("user_value", _V6, 1200),
    ("tool_value", _V6, 1248),
    ("six_force_value", _V6, 1304),
    ("target_quaternion", _V4, 1352),  # [qw, qx, qy, qz]
    ("actual_quaternion", _V4, 1384),  # [qw, qx, qy, qz]
    ("auto_manual_mode", "<u2", 1416),
    ("export_status", "<u2", 1418),
    ("safety_state", "u1", 1420),
]

FEEDBACK_DTYPE = np.dtype(
    {
        "names": [f[0] for f in _FEEDBACK_FIELDS],
        "formats": [f[1] for f in _FEEDBACK_FIELDS],
        "offsets": [f[2] for f in _FEEDBACK_FIELDS],
        "itemsize": FEEDBACK_SIZE,
    }
)
if FEEDBACK_DTYPE.itemsize != FEEDBACK_SIZE:
    raise AssertionError(f"feedback dtype is {FEEDBACK_DTYPE.itemsize} bytes, not {FEEDBACK_SIZE}")
for _name, _fmt, _off in _FEEDBACK_FIELDS:
    if FEEDBACK_DTYPE.fields[_name][1] != _off:
        raise AssertionError(f"feedback field {_name} at {FEEDBACK_DTYPE.fields[_name][1]}, not {_off}")
FEEDBACK_OFFSETS: dict[str, int] = {n: o for n, _, o in _FEEDBACK_FIELDS}


def _t6(v) -> tuple[float, ...]:
    return tuple(float(x) for x in v)


@dataclass(frozen=True)
class Feedback:
    """The fields of one feedback packet that the pipeline uses, in wire units.

    Angles in degrees (`*_rad` properties give radians), tool vectors (x, y, z mm, rx, ry, rz deg)
    of the flange in the active user/tool frames, timestamp in Unix ms. Bit fields as integers:
    digital_outputs bit0 = DO1; safety_state is active-low. The published packet has no tool-DO
    field: read tool outputs with GetToolDO(i).
    """

    robot_mode: int = int(RobotMode.DISABLED)
    q_actual: tuple[float, ...] = (0.0,) * 6
    q_target: tuple[float, ...] = (0.0,) * 6
    qd_actual: tuple[float, ...] = (0.0,) * 6
    tool_vector_actual: tuple[float, ...] = (0.0,) * 6
    tool_vector_target: tuple[float, ...] = (0.0,) * 6
    current_command_id: int = 0
    collision_state: int = 0
    digital_inputs: int = 0
    digital_outputs: int = 0
    speed_scaling: float = 100.0
    timestamp: int = 0
    run_time: int = 0
    enable_status: int = 0
    running_status: int = 0
    error_status: int = 0
    brake_status: int = 0
    user: int = 0
    tool: int = 0
    cr_robot_type: int = NOVA2_ROBOT_TYPE
    safety_state: int = 0xFF

    @property
    def q_actual_rad(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.q_actual, dtype=np.float64))

    @property
    def q_target_rad(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.q_target, dtype=np.float64))

    @property
    def qd_actual_rad_s(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.qd_actual, dtype=np.float64))

    @property
    def mode_name(self) -> str:
        return ROBOT_MODES.get(self.robot_mode, f"unknown RobotMode {self.robot_mode}")


_FEEDBACK_FIELD_NAMES = [f.name for f in fields(Feedback)]


def pack_feedback(state: Feedback) -> bytes:
    """One 1440-byte packet carrying `state` (length and test value filled in, the rest zero)."""
    rec = np.zeros((), dtype=FEEDBACK_DTYPE)
    rec["len"] = FEEDBACK_SIZE
    rec["test_value"] = FEEDBACK_TEST_VALUE
    for name in _FEEDBACK_FIELD_NAMES:
        rec[name] = getattr(state, name)
    out = rec.tobytes()
    assert len(out) == FEEDBACK_SIZE
    return out


def feedback_record(buf: bytes) -> np.void:
    """The raw structured record of a validated packet (every published field)."""
    if len(buf) != FEEDBACK_SIZE:
        raise DobotProtocolError(f"feedback packet is {len(buf)} bytes, expected {FEEDBACK_SIZE}")
    rec = np.frombuffer(buf, dtype=FEEDBACK_DTYPE, count=1)[0]
    if int(rec["len"]) != FEEDBACK_SIZE:
        raise DobotProtocolError(f"feedback length field is {int(rec['len'])}, expected {FEEDBACK_SIZE}")
    if int(rec["test_value"]) != FEEDBACK_TEST_VALUE:
        raise DobotProtocolError(
            f"feedback test value is {int(rec['test_value']):#x}, expected {FEEDBACK_TEST_VALUE:#x} "
            "(not a Dobot V4 feedback stream, or out of step)"
        )
    return rec


def parse_feedback(buf: bytes) -> Feedback:
    """Validate (length 1440, length field, test value) and decode one packet."""
    rec = feedback_record(buf)
    kw = {}
    for f in fields(Feedback):
        v = rec[f.name]
        if f.name == "speed_scaling":
            kw[f.name] = float(v)
        elif np.ndim(v):
            kw[f.name] = _t6(v)
        else:
            kw[f.name] = int(v)
    return Feedback(**kw)


def find_packet_start(buf: bytes) -> int:
    """Offset of the first plausible packet start (length field 1440 and test value at +48), or -1."""
    head = FEEDBACK_SIZE.to_bytes(2, "little")
    test = FEEDBACK_TEST_VALUE.to_bytes(8, "little")
    i = buf.find(head)
    while i >= 0:
        if buf[i + 48 : i + 56] == test or len(buf) < i + 56:
            return i
        i = buf.find(head, i + 1)
    return -1
