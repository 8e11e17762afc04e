"""Dobot TCP/IP remote-control protocol, firmware V4 (Nova 2): the dashboard's text format, i.e. the
requests `Name(args)` a client sends on port 29999 and the replies `ErrorID,{values},Name(args);`.

Pure: no sockets. Units are the wire's (mm, degrees); callers convert at the edge
(`pipeline.robot.frames`). The codes in a reply are explained in `pipeline.robot.codes`, the real-time
feedback packet in `pipeline.robot.feedback`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

DASHBOARD_PORT = 29999
MAX_REPLY_BYTES = 1024  # the vendor client reads a reply with one recv(1024)
NOT_TCP_MODE = "Control Mode Is Not Tcp"


class DobotProtocolError(ValueError):
    """Bytes from (or for) the controller that do not follow the protocol."""


class DobotNotTcpMode(DobotProtocolError):
    """The controller answered `Control Mode Is Not Tcp`: switch it to TCP mode (RequestControl())."""


# Requests ------------------------------------------------------------------------------------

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
        """The command name in lower case, the form commands are looked up by."""
        return self.name.lower()

    def kw(self) -> dict[str, str]:
        """The named arguments as a dict (lower-case name -> raw text)."""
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
        """The bytes received after the last complete request."""
        return self._buf


# Replies -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reply:
    """`ErrorID,{v1,...},Name(args);` parsed: the values are the raw top-level texts in the braces."""

    error_id: int
    values: tuple[str, ...]
    echo: str

    @property
    def ok(self) -> bool:
        """Whether the controller accepted the command (ErrorID 0)."""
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
