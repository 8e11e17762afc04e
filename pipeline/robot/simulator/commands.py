"""The simulated controller's dashboard commands: which state accepts which command, and what each
command does to a `ControllerState` and answers.

`COMMANDS` maps a request's lower-case name to its handler; `execute` runs one (the caller holds the
server's lock) and `reply_line` writes the answer. A command that is not in the table answers -10000.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from pipeline.robot.codes import ALARM_ESTOP, ALARM_SOFTWARE_ESTOP
from pipeline.robot.frames import T_to_dobot_pose, dobot_pose_to_T
from pipeline.robot.protocol import MAX_REPLY_BYTES, Request
from pipeline.robot.simulator.args import (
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
from pipeline.robot.simulator.controller import ControllerState, set_bit
from pipeline.robot.simulator.motion import QueuedCommand

MAX_QUEUE = 4096
# The commands a controller still accepts with the e-stop pressed, in alarm, and powered off.
_ALWAYS = frozenset({"robotmode", "geterrorid", "emergencystop", "stop"})
_IN_ALARM = _ALWAYS | {"clearerror"}
_POWERED_OFF = _IN_ALARM | {"poweron", "getangle", "getpose", "getcurrentcommandid", "gettooldo"}

Handler = Callable[[ControllerState, Request], Sequence[str] | None]


def reply_line(code: int, values: Sequence[str], echo: str) -> str:
    """`ErrorID,{values},echo;`, with the echo cut short when the line would reach MAX_REPLY_BYTES."""
    out = f"{code},{{{','.join(values)}}},{echo};"
    if len(out.encode("ascii", "replace")) >= MAX_REPLY_BYTES:
        out = f"{code},{{{','.join(values)}}},{echo.split('(', 1)[0][:64]}(...);"
    return out


def _gate(st: ControllerState, key: str) -> int:
    """The ErrorID that refuses command `key` in the current state (0: accepted)."""
    if st.estop and key not in _ALWAYS:
        return -3
    if st.alarms and key not in _IN_ALARM:
        return -2
    if not st.powered and key not in _POWERED_OFF:
        return -4
    return 0


def execute(st: ControllerState, req: Request, handler: Handler) -> tuple[int, Sequence[str]]:
    """(ErrorID, reply values) of one request: refused by the state gate, refused by its own argument
    checks, or run."""
    code = _gate(st, req.key)
    if code:
        return code, ()
    try:
        return 0, handler(st, req) or ()
    except CmdError as e:
        return e.code, ()


def _enqueue(st: ControllerState, cmd: QueuedCommand) -> tuple[str]:
    if not st.enabled or len(st.queue) >= MAX_QUEUE:
        raise CmdError(-1)
    st.next_id += 1
    cmd.id = st.next_id
    st.queue.append(cmd)
    return (str(cmd.id),)


# Power, enable, errors ---------------------------------------------------------------------------


def _enable_robot(st: ControllerState, req: Request):
    if req.kwargs:
        raise CmdError(-20000)
    parse_positional(req, (0, 1, 4, 5), [(0.0, 2.0, False), None, None, None, (0, 1, True)])
    st.enabled = True
    st.paused = False


def _disable_robot(st: ControllerState, req: Request):
    check_no_args(req)
    st.halt()
    st.enabled = False


def _clear_error(st: ControllerState, req: Request):
    check_no_args(req)
    st.alarms.clear()


def _power_on(st: ControllerState, req: Request):
    check_no_args(req)
    st.powered = True


def _emergency_stop(st: ControllerState, req: Request):
    if req.kwargs:
        raise CmdError(-20000)
    (on,) = parse_positional(req, (1,), [(0, 1, True)])
    if on:
        st.estop = True
        st.alarm(ALARM_ESTOP, ALARM_SOFTWARE_ESTOP)
    else:
        st.estop = False


# Motion ------------------------------------------------------------------------------------------


def _speed_factor(st: ControllerState, req: Request):
    if req.kwargs:
        raise CmdError(-20000)
    (v,) = parse_positional(req, (1,), [(1, 100, True)])
    st.speed_factor = int(v)


def _movj(st: ControllerState, req: Request):
    key, vals = parse_target(req)
    opts = parse_options(req, MOV_OPTS, skip=("joint", "pose"))
    v = opts.get("v", 100.0)
    if key == "joint":
        return _enqueue(st, QueuedCommand(0, "movj_joint", q=np.deg2rad(vals), v=v))
    return _enqueue(st, QueuedCommand(0, "movj_pose", T=dobot_pose_to_T(vals), v=v))


def _movl(st: ControllerState, req: Request):
    key, vals = parse_target(req)
    opts = parse_options(req, MOVL_OPTS, skip=("joint", "pose"))
    T = dobot_pose_to_T(vals) if key == "pose" else st.model.fk_flange(np.deg2rad(vals))
    speed = opts["speed"] / 1000.0 if "speed" in opts else None
    return _enqueue(st, QueuedCommand(0, "movl", T=T, v=opts.get("v", 100.0), speed_m_s=speed))


def _servoj(st: ControllerState, req: Request):
    q = parse_positional(req, (6,), [None] * 6)
    opts = parse_options(req, SERVO_OPTS)
    return _enqueue(st, QueuedCommand(0, "servoj", q=np.deg2rad(q), t=opts.get("t", 0.1)))


def _stop(st: ControllerState, req: Request):
    check_no_args(req)
    st.halt()


def _pause(st: ControllerState, req: Request):
    check_no_args(req)
    if st.active is not None or st.queue:
        st.paused = True


def _continue(st: ControllerState, req: Request):
    check_no_args(req)
    st.paused = False


# Queries -----------------------------------------------------------------------------------------


def _get_angle(st: ControllerState, req: Request):
    check_no_args(req)
    return format_values(np.rad2deg(st.q))


def _get_pose(st: ControllerState, req: Request):
    kw = req.kw()
    if req.args or (kw and set(kw) != {"user", "tool"}):
        raise CmdError(-20000)
    parse_options(req, MOV_OPTS[:2])
    return format_values(T_to_dobot_pose(st.model.fk_flange(st.q)))


def _robot_mode(st: ControllerState, req: Request):
    check_no_args(req)
    return (str(int(st.mode())),)


def _get_error_id(st: ControllerState, req: Request):
    check_no_args(req)
    return ("[[" + ",".join(str(a) for a in st.alarms) + "],[],[],[],[],[],[]]",)


def _get_current_command_id(st: ControllerState, req: Request):
    check_no_args(req)
    return (str(st.current_id),)


# I/O ---------------------------------------------------------------------------------------------


def _tool_do(st: ControllerState, req: Request):
    return _enqueue(st, QueuedCommand(0, "tooldo", io=parse_io(req, 2)))


def _tool_do_instant(st: ControllerState, req: Request):
    st.tool_do = set_bit(st.tool_do, *parse_io(req, 2))


def _get_tool_do(st: ControllerState, req: Request):
    if req.kwargs:
        raise CmdError(-20000)
    (i,) = parse_positional(req, (1,), [(1, 2, True)])
    return (str((st.tool_do >> (int(i) - 1)) & 1),)


def _do(st: ControllerState, req: Request):
    return _enqueue(st, QueuedCommand(0, "do", io=parse_io(req, 16)))


def _do_instant(st: ControllerState, req: Request):
    st.do = set_bit(st.do, *parse_io(req, 16))


COMMANDS: dict[str, Handler] = {
    "enablerobot": _enable_robot,
    "disablerobot": _disable_robot,
    "clearerror": _clear_error,
    "poweron": _power_on,
    "emergencystop": _emergency_stop,
    "speedfactor": _speed_factor,
    "movj": _movj,
    "movl": _movl,
    "servoj": _servoj,
    "stop": _stop,
    "pause": _pause,
    "continue": _continue,
    "getangle": _get_angle,
    "getpose": _get_pose,
    "robotmode": _robot_mode,
    "geterrorid": _get_error_id,
    "getcurrentcommandid": _get_current_command_id,
    "tooldo": _tool_do,
    "tooldoinstant": _tool_do_instant,
    "gettooldo": _get_tool_do,
    "do": _do,
    "doinstant": _do_instant,
}
