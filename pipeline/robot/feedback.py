"""Dobot TCP/IP remote-control protocol, firmware V4 (Nova 2): the 1440-byte little-endian real-time
feedback packet (port 30004 every 8 ms, 30005 every 200 ms), its layout as a numpy dtype at the
published offsets, and `Feedback`, the fields of it that the pipeline uses.

Pure: no sockets. Units are the wire's (mm, degrees); the `*_rad` properties give radians.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from pipeline.robot.codes import ROBOT_MODES, RobotMode
from pipeline.robot.protocol import DobotProtocolError

FEEDBACK_PORT = 30004
FEEDBACK_SIZE = 1440
FEEDBACK_TEST_VALUE = 0x0123456789ABCDEF
NOVA2_ROBOT_TYPE = 101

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
        """Actual joints (6,), rad."""
        return np.deg2rad(np.asarray(self.q_actual, dtype=np.float64))

    @property
    def q_target_rad(self) -> np.ndarray:
        """Target joints (6,), rad."""
        return np.deg2rad(np.asarray(self.q_target, dtype=np.float64))

    @property
    def qd_actual_rad_s(self) -> np.ndarray:
        """Actual joint speeds (6,), rad/s."""
        return np.deg2rad(np.asarray(self.qd_actual, dtype=np.float64))

    @property
    def mode_name(self) -> str:
        """The RobotMode in words."""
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
