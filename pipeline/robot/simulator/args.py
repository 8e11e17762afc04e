"""Argument checks of the simulated controller's dashboard commands (`commands.py`).

Each helper reads a parsed `Request` and returns its values, or raises `CmdError` with the code the
firmware V4 controller answers: -20000 for a wrong argument count or an unknown named argument,
-3000X / -4000X for the type / range of the X-th positional argument and -5000X / -6000X for the type /
range of the X-th optional (named) argument, X counted in the documented order of the options
(`pipeline.robot.codes.param_error`).
"""

from __future__ import annotations

import numpy as np

from pipeline.robot.codes import param_error
from pipeline.robot.protocol import Request, parse_number_list

# (name, lo, hi, lo_inclusive, integer) per option, in documented order (the index X of -5000X/-6000X).
MOV_OPTS = (("user", 0, 50, True, True), ("tool", 0, 50, True, True), ("a", 0, 100, False, False),
            ("v", 0, 100, False, False), ("cp", 0, 100, True, False))
MOVL_OPTS = MOV_OPTS[:4] + (("speed", 0, 1600, False, False), ("cp", 0, 100, True, False),
                             ("r", 0, 100, True, False))
SERVO_OPTS = (("t", 0.004, 3600, True, False), ("aheadtime", 20, 100, True, False),
              ("gain", 200, 1000, True, False))


class CmdError(Exception):
    """A command refused with the controller's error code `code` (the reply's ErrorID)."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def parse_number(text: str, code: int, integer: bool = False) -> float:
    """`text` as a finite float (a whole number when `integer`); CmdError(code) otherwise."""
    try:
        v = float(text)
    except ValueError:
        raise CmdError(code) from None
    if not np.isfinite(v) or (integer and v != int(v)):
        raise CmdError(code)
    return v


def parse_options(req: Request, spec, skip: tuple[str, ...] = ()) -> dict[str, float]:
    """The named arguments of `spec` present in `req`, checked for type and range; any other name not
    in `skip` is -20000."""
    kw = req.kw()
    names = [s[0] for s in spec]
    if any(k not in names and k not in skip for k in kw):
        raise CmdError(-20000)
    out = {}
    for i, (name, lo, hi, lo_inc, integer) in enumerate(spec, 1):
        if name in kw:
            v = parse_number(kw[name], param_error("opt_type", i), integer)
            if not ((v >= lo if lo_inc else v > lo) and v <= hi):
                raise CmdError(param_error("opt_range", i))
            out[name] = v
    return out


def parse_positional(req: Request, counts: tuple[int, ...], ranges) -> list[float]:
    """Positional numeric args; `ranges[i]` = (lo, hi, integer) or None."""
    if len(req.args) not in counts:
        raise CmdError(-20000)
    vals = []
    for i, text in enumerate(req.args):
        lo, hi, integer = ranges[i] if ranges[i] is not None else (-np.inf, np.inf, False)
        v = parse_number(text, param_error("type", i + 1), integer)
        if not lo <= v <= hi:
            raise CmdError(param_error("range", i + 1))
        vals.append(v)
    return vals


def check_no_args(req: Request) -> None:
    """-20000 unless the request has no arguments at all."""
    if req.args or req.kwargs:
        raise CmdError(-20000)


def parse_target(req: Request, allow_joint: bool = True) -> tuple[str, np.ndarray]:
    """The one motion target of a MovJ/MovL: ("joint" | "pose", its (6,) values as sent)."""
    kw = req.kw()
    keys = [k for k in ("joint", "pose") if k in kw and (allow_joint or k == "pose")]
    if req.args or len(keys) != 1:
        raise CmdError(-20000)
    try:
        vals = np.array(parse_number_list(kw[keys[0]]))
    except ValueError:
        raise CmdError(param_error("type", 1)) from None
    if vals.shape != (6,):
        raise CmdError(param_error("type", 1))
    return keys[0], vals


def parse_io(req: Request, n_ports: int) -> tuple[int, int]:
    """(port 1..n_ports, state 0/1) of a DO/ToolDO command."""
    if req.kwargs:
        raise CmdError(-20000)
    i, s = parse_positional(req, (2,), [(1, n_ports, True), (0, 1, True)])
    return int(i), int(s)


def format_values(values, decimals: int = 4) -> list[str]:
    """Reply values with `decimals` decimals."""
    return [f"{float(v):.{decimals}f}" for v in values]
