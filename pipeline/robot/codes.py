"""Dobot TCP/IP remote-control protocol, firmware V4 (Nova 2): the codes a controller reports and what
they mean: RobotMode values, reply ErrorIDs and controller alarm ids (GetErrorID()).

The tables follow the V4 guides (TCP/IP remote control, G4.5 2.3); where a guide gives only a range,
the function that computes an id says how we number inside it.
"""

from __future__ import annotations

import enum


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
