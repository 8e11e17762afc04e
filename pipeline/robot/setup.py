"""The robot as it stands at dispatch: its tool, its base and its joint limits (`RobotSetup`).

A setup comes from a robot config file (JSON or TOML) and flags that override it (`load_robot_setup`):

```toml
[tool]                       # T_flange_tcp: the TCP in the flange (Link6) frame
offset = [0.0, 0.0, 0.166, 0.0, 0.0, 0.0]   # x, y, z m[, rx, ry, rz deg]; or  matrix = [[...4x4...]]
[base]                       # T_world_base: the robot base in the session's world frame
pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]       # or  matrix = [[...]]  or  file = "T_world_base.txt"
[joint_limits]               # may only narrow the Nova 2's own limits
min_deg = [-360, -180, -156, -360, -360, -360]
max_deg = [360, 180, 156, 360, 360, 360]
```

Angles of a pose are degrees about fixed axes X -> Y -> Z (R = Rz @ Ry @ Rx, the Dobot convention);
lengths are metres. Every error names the file (or flag), the field and what was expected.
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline.robot.frames import T_to_pose_m_deg, pose_m_deg_to_T, tool_transform
from pipeline.robot.model import JOINT_NAMES, Q_MAX, Q_MIN, Nova2Model
from pipeline.robot.plan import Check, Preflight

MAX_TOOL_M = 0.5  # a tool farther than this from the flange is almost surely millimetres given as metres
MAX_BASE_M = 10.0
SECTIONS = {"tool": ("offset", "matrix", "file"), "base": ("pose", "matrix", "file"),
            "joint_limits": ("min_deg", "max_deg")}


class RobotSetupError(ValueError):
    """A robot config or flag that does not hold what is expected; names the file or flag and the field."""

    def __init__(self, where: str, field_name: str, message: str) -> None:
        super().__init__(f"{where}: {field_name}: {message}")
        self.where, self.field, self.message = where, field_name, message


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class RobotSetup:
    """Tool, base and joint limits of the arm (arrays read-only).

    T_flange_tcp (4, 4): the TCP in the flange frame; T_world_base (4, 4): the robot base in the world
    (the session's frame); q_min, q_max (6,) rad; base_given: whether a base pose was given (else the
    world is the robot base); source: where the values came from, in words.
    """

    T_flange_tcp: np.ndarray = field(default_factory=tool_transform)
    T_world_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    q_min: np.ndarray = field(default_factory=lambda: Q_MIN.copy())
    q_max: np.ndarray = field(default_factory=lambda: Q_MAX.copy())
    base_given: bool = False
    source: str = "defaults"

    def __post_init__(self) -> None:
        for name in ("T_flange_tcp", "T_world_base", "q_min", "q_max"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        check_rigid(self.T_flange_tcp, "setup", "T_flange_tcp")
        check_rigid(self.T_world_base, "setup", "T_world_base")
        _check_limits(self.q_min, self.q_max, "setup")

    @property
    def narrows_limits(self) -> bool:
        """Whether the joint limits are narrower than the Nova 2's own."""
        return bool(np.any(self.q_min > Q_MIN + 1e-12) or np.any(self.q_max < Q_MAX - 1e-12))

    def model(self, ik_config=None) -> Nova2Model:
        """The Nova 2 with this tool, IK kept inside these joint limits."""
        return Nova2Model(T_flange_tcp=self.T_flange_tcp, ik_config=ik_config, q_min=self.q_min, q_max=self.q_max)

    def describe(self) -> list[str]:
        """The setup in words (mm, deg), one line per part."""
        def pose(T) -> str:
            v = T_to_pose_m_deg(T)
            return (f"({v[0] * 1000:.1f}, {v[1] * 1000:.1f}, {v[2] * 1000:.1f}) mm, "
                    f"({v[3]:.2f}, {v[4]:.2f}, {v[5]:.2f}) deg")
        lim = ", ".join(f"[{np.rad2deg(a):.0f}, {np.rad2deg(b):.0f}]" for a, b in zip(self.q_min, self.q_max))
        return [f"tool T_flange_tcp: {pose(self.T_flange_tcp)}",
                f"base T_world_base: {pose(self.T_world_base) if self.base_given else 'world = robot base'}",
                f"joint limits (deg): {lim}" + ("" if self.narrows_limits else " (the Nova 2's own)"),
                f"from: {self.source}"]

    def to_config(self) -> dict:
        """The setup as a robot config (JSON-able; `load_robot_setup` reads it back)."""
        out = {"tool": {"matrix": self.T_flange_tcp.tolist()},
               "joint_limits": {"min_deg": np.rad2deg(self.q_min).tolist(), "max_deg": np.rad2deg(self.q_max).tolist()}}
        if self.base_given:
            out["base"] = {"matrix": self.T_world_base.tolist()}
        return out


def check_rigid(T: np.ndarray, where: str, field_name: str, max_m: float | None = None) -> np.ndarray:
    """Raise unless T is a finite rigid 4x4 (rotation block orthonormal, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise RobotSetupError(where, field_name, f"expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise RobotSetupError(where, field_name, "holds a non-finite value")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise RobotSetupError(where, field_name, f"last row should be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-5 or np.linalg.det(R) < 0:
        raise RobotSetupError(where, field_name, f"the rotation block is not a rotation (|R^T R - I| = {err:.2g}, "
                                                 f"det {np.linalg.det(R):.3g})")
    dist = float(np.linalg.norm(T[:3, 3]))
    if max_m is not None and dist > max_m:
        raise RobotSetupError(where, field_name, f"the translation is {dist:g} m; expected at most {max_m:g} m "
                                                 "(lengths are metres, not millimetres)")
    return T


def _check_limits(q_min: np.ndarray, q_max: np.ndarray, where: str) -> None:
    for j, name in enumerate(JOINT_NAMES):
        if not (Q_MIN[j] - 1e-9 <= q_min[j] < q_max[j] <= Q_MAX[j] + 1e-9):
            raise RobotSetupError(where, f"joint_limits.{name}",
                                  f"expected {np.rad2deg(Q_MIN[j]):.0f} <= min < max <= {np.rad2deg(Q_MAX[j]):.0f} deg "
                                  f"(the Nova 2's own limits), got [{np.rad2deg(q_min[j]):.2f}, "
                                  f"{np.rad2deg(q_max[j]):.2f}]")


def _numbers(value, where: str, field_name: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise RobotSetupError(where, field_name, f"expected numbers, got {value!r}") from None
    if not np.all(np.isfinite(v)):
        raise RobotSetupError(where, field_name, "holds a non-finite value")
    return v


def pose_from_numbers(v: np.ndarray, where: str, field_name: str, max_m: float) -> np.ndarray:
    """4x4 from 3 or 6 numbers (x, y, z m[, rx, ry, rz deg]), 12 (3x4) or 16 (4x4, row-major)."""
    if v.size in (3, 6):
        T = pose_m_deg_to_T(v)
    elif v.size in (12, 16):
        T = np.vstack([v.reshape(-1, 4), [0.0, 0.0, 0.0, 1.0]])[:4] if v.size == 12 else v.reshape(4, 4)
    else:
        raise RobotSetupError(where, field_name, "expected x,y,z[,rx,ry,rz] (m, deg), a 3x4 or a 4x4 matrix; "
                                                 f"got {v.size} numbers")
    return check_rigid(T, where, field_name, max_m)


def read_pose_file(path: Path, field_name: str, max_m: float) -> np.ndarray:
    """A pose from a text file (numbers, `#` comments) or JSON (a list, or under "matrix", "T" or "pose")."""
    where = str(path)
    if not path.is_file():
        raise RobotSetupError(where, field_name, "no such file")
    text = path.read_text(errors="replace")
    if text.lstrip().startswith(("{", "[")):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise RobotSetupError(where, field_name, f"not valid JSON ({e.msg} at line {e.lineno})") from None
        if isinstance(data, dict):
            key = next((k for k in ("matrix", "T", "pose", field_name) if k in data), None)
            if key is None:
                raise RobotSetupError(where, field_name, f"expected a list, or one of the keys matrix, T, pose, "
                                                         f"{field_name}; got keys {sorted(data)}")
            data = data[key]
        return pose_from_numbers(_numbers(data, where, field_name), where, field_name, max_m)
    body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    tokens = re.sub(r"[,;\[\]()]", " ", body).split()
    try:
        v = np.array([float(t) for t in tokens])
    except ValueError as e:
        raise RobotSetupError(where, field_name, f"expected numbers only ({e})") from None
    return pose_from_numbers(v, where, field_name, max_m)


def parse_pose_arg(text: str, flag: str, max_m: float, base_dir: Path | None = None) -> np.ndarray:
    """A flag's pose: comma/space separated numbers (see `pose_from_numbers`) or a file holding them."""
    tokens = re.sub(r"[,;\[\]()]", " ", text).split()
    try:
        v = np.array([float(t) for t in tokens])
    except ValueError:
        path = Path(text)
        if base_dir is not None and not path.is_absolute():
            path = base_dir / path
        if not path.is_file():
            raise RobotSetupError(flag, "value", f"expected x,y,z[,rx,ry,rz] (m, deg), 16 numbers of a 4x4, or a "
                                                 f"file holding them; {text!r} is neither numbers nor a file") from None
        return read_pose_file(path, flag.lstrip("-").replace("-", "_"), max_m)
    if not np.all(np.isfinite(v)):
        raise RobotSetupError(flag, "value", "holds a non-finite value")
    return pose_from_numbers(v, flag, "value", max_m)


def _read_config(path: Path) -> dict:
    where = str(path)
    if not path.is_file():
        raise RobotSetupError(where, "file", "no such robot config file")
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(path.read_text())
        else:
            data = json.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise RobotSetupError(where, "file", f"not valid TOML ({e})") from None
    except json.JSONDecodeError as e:
        raise RobotSetupError(where, "file", f"not valid JSON ({e.msg} at line {e.lineno}); use .toml for TOML") from None
    if not isinstance(data, dict):
        raise RobotSetupError(where, "file", "expected an object with the sections tool, base, joint_limits")
    unknown = sorted(set(data) - set(SECTIONS) - {"robot"})
    if unknown:
        raise RobotSetupError(where, unknown[0], f"unknown section; expected {', '.join(SECTIONS)}")
    if "robot" in data and str(data["robot"]).lower() not in ("nova2", "nova 2", "dobot nova 2"):
        raise RobotSetupError(where, "robot", f"expected \"nova2\", got {data['robot']!r}")
    for sec, keys in SECTIONS.items():
        body = data.get(sec, {})
        if not isinstance(body, dict):
            raise RobotSetupError(where, sec, f"expected a table with {' or '.join(keys)}, got {body!r}")
        bad = sorted(set(body) - set(keys))
        if bad:
            raise RobotSetupError(where, f"{sec}.{bad[0]}", f"unknown field; expected one of {', '.join(keys)}")
    return data


def _section_pose(data: dict, sec: str, path: Path, max_m: float) -> np.ndarray | None:
    body = data.get(sec, {})
    given = [k for k in SECTIONS[sec] if k in body]
    if not given:
        return None
    if len(given) > 1:
        raise RobotSetupError(str(path), sec, f"give one of {', '.join(given)}, not several")
    key = given[0]
    if key == "file":
        return read_pose_file(path.parent / str(body[key]), sec, max_m)
    v = _numbers(body[key], str(path), f"{sec}.{key}")
    if key == "matrix" and v.size not in (12, 16):
        raise RobotSetupError(str(path), f"{sec}.{key}", f"expected a 4x4 (or 3x4) matrix, got {v.size} numbers")
    if key != "matrix" and v.size not in (3, 6):
        raise RobotSetupError(str(path), f"{sec}.{key}", f"expected 3 or 6 numbers (x, y, z m[, rx, ry, rz deg]), "
                                                         f"got {v.size}")
    return pose_from_numbers(v, str(path), f"{sec}.{key}", max_m)


def load_robot_setup(config: str | Path | None = None, *, tool_offset: str | None = None,
                     T_world_base: str | None = None) -> RobotSetup:
    """A `RobotSetup` from a robot config file and the flags `--tool-offset` / `--T-world-base` (which win).

    Args:
        config: a .json or .toml robot config (see the module docstring), or None.
        tool_offset: "x,y,z[,rx,ry,rz]" (m, deg) in the flange frame, 16 numbers of a 4x4, or a file.
        T_world_base: the same forms, for the robot base in the world.
    """
    T_tool, T_base, lo, hi, parts = tool_transform(), np.eye(4), Q_MIN.copy(), Q_MAX.copy(), []
    base_given = False
    if config is not None:
        path = Path(config)
        data = _read_config(path)
        tool = _section_pose(data, "tool", path, MAX_TOOL_M)
        base = _section_pose(data, "base", path, MAX_BASE_M)
        if tool is not None:
            T_tool = tool
        if base is not None:
            T_base, base_given = base, True
        lim = data.get("joint_limits", {})
        for key in ("min_deg", "max_deg"):
            if key in lim:
                v = _numbers(lim[key], str(path), f"joint_limits.{key}")
                if v.size != 6:
                    raise RobotSetupError(str(path), f"joint_limits.{key}", f"expected 6 angles in degrees, got {v.size}")
                if key == "min_deg":
                    lo = np.deg2rad(v)
                else:
                    hi = np.deg2rad(v)
        _check_limits(lo, hi, str(path))
        parts.append(str(path))
    if tool_offset is not None:
        T_tool = parse_pose_arg(tool_offset, "--tool-offset", MAX_TOOL_M)
        parts.append("--tool-offset")
    if T_world_base is not None:
        T_base, base_given = parse_pose_arg(T_world_base, "--T-world-base", MAX_BASE_M), True
        parts.append("--T-world-base")
    return RobotSetup(T_tool, T_base, lo, hi, base_given, " + ".join(parts) or "defaults")


def check_setup_limits(prepared, setup: RobotSetup):
    """`prepared` with one more pre-flight check, "setup-joint-limits", when the setup narrows the limits.

    IK already keeps every waypoint inside them; this also catches the samples between waypoints and
    the start pose. Returns `prepared` unchanged when the limits are the arm's own.
    """
    if not setup.narrows_limits:
        return prepared
    q = prepared.plan.q
    over = np.maximum(q - setup.q_max, setup.q_min - q) if len(q) else np.zeros((0, 6))
    bad = np.argwhere(over > 1e-9)
    if len(bad):
        k, j = (int(x) for x in bad[0])
        check = Check("setup-joint-limits", False, f"sample {k}: {JOINT_NAMES[j]} at {np.rad2deg(q[k, j]):.1f} deg is "
                      f"outside the configured limits [{np.rad2deg(setup.q_min[j]):.1f}, "
                      f"{np.rad2deg(setup.q_max[j]):.1f}] deg ({setup.source}).", k)
    else:
        check = Check("setup-joint-limits", True, f"all {len(q)} samples inside the configured joint limits "
                                                  f"({setup.source}).")
    pf = Preflight(prepared.preflight.checks + (check,))
    summary = [s for s in prepared.summary if not s.startswith("pre-flight")]
    summary.append("pre-flight OK" if pf.ok else
                   "pre-flight REFUSES: " + "; ".join(f"{c.name}: {c.detail}" for c in pf.failures))
    return replace(prepared, preflight=pf, summary=summary)
