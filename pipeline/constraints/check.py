"""`emboalign-viz constraints check`: compile and evaluate a program once, report per constraint.

The report is bounded whatever the program: it has at most `ProgramLimits.max_constraints` rows (a
program over a cap is refused with the cap named), and every name, docstring and message in it is
capped (`sandbox.caps`), so that the printed report stays a few hundred KB at most. It also says which
sandbox layers were active (`Sandbox.layers`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.constraints.parse import parse_program
from pipeline.constraints.rekep import import_rekep
from pipeline.constraints.sandbox.caps import NAME_CHARS, cap_text
from pipeline.constraints.sandbox.host import Sandbox
from pipeline.constraints.sandbox.records import SandboxConfig


@dataclass(frozen=True)
class CheckRow:
    """One constraint's line of the report: its value on the given inputs, or why it has none."""

    name: str
    scope: str  # "goal" | "path" | "uniform"
    stage: int
    doc: str
    value: float | None  # None when it failed
    error: str | None
    vectorized: bool | None

    @property
    def satisfied(self) -> bool | None:
        """value <= 0; None when it failed."""
        return None if self.value is None else self.value <= 0.0


@dataclass(frozen=True)
class CheckReport:
    """Result of `check_program`; `ok` is True when every constraint compiled and evaluated."""

    source_path: str | None
    rows: tuple[CheckRow, ...]
    program_error: str | None
    num_stages: int
    ee: tuple[float, float, float] | None
    num_keypoints: int
    layers: dict | None = None  # Sandbox.layers: {layer: {"active": bool, "detail": str}}

    @property
    def ok(self) -> bool:
        """Every constraint compiled and evaluated (and there is at least one)."""
        return self.program_error is None and bool(self.rows) and all(r.error is None for r in self.rows)

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-ready data (`--json`)."""
        return {
            "ok": self.ok,
            "source": self.source_path,
            "program_error": self.program_error,
            "num_stages": self.num_stages,
            "num_keypoints": self.num_keypoints,
            "ee": list(self.ee) if self.ee is not None else None,
            "rows": [asdict(r) | {"satisfied": r.satisfied} for r in self.rows],
            "layers": self.layers,
        }

    def format_text(self) -> str:
        """The report as text, one line per constraint."""
        lines = [f"program: {self.source_path or '<source>'}  stages: {self.num_stages}  keypoints: {self.num_keypoints}"]
        if self.program_error:
            lines.append(f"program error: {self.program_error}")
        width = min(max([len(r.name) for r in self.rows] + [10]), 48)
        for r in self.rows:
            where = f"{r.scope:<4} s{r.stage}"
            if r.error:
                lines.append(f"  FAIL  {r.name:<{width}}  {where}  {r.error}")
            else:
                mark = "ok  " if r.satisfied else "viol"
                lines.append(f"  {mark}  {r.name:<{width}}  {where}  {r.value:+.6g}  {r.doc}")
        if self.layers:
            on = [k for k, v in self.layers.items() if v.get("active")]
            off = [f"{k} ({v.get('detail')})" for k, v in self.layers.items() if not v.get("active")]
            lines.append("sandbox layers active: " + (", ".join(on) or "none") + (
                "; not active: " + "; ".join(off) if off else ""))
        lines.append("OK: every constraint compiled and evaluated" if self.ok else "NOT OK")
        return "\n".join(lines)


def load_keypoints(path: str | Path) -> np.ndarray:
    """(K, 3) keypoints from a .npy file or a JSON file (a list, or an object with init_keypoint_positions)."""
    path = Path(path)
    if path.suffix == ".npy":
        kp = np.load(path, allow_pickle=False)
    else:
        data = json.loads(path.read_text())
        if isinstance(data, dict):
            data = data.get("init_keypoint_positions", data.get("keypoints"))
        kp = np.asarray(data, dtype=np.float64)
    if kp.ndim != 2 or kp.shape[1] != 3:
        raise ValueError(f"{path}: keypoints should be (K, 3), got {kp.shape}")
    return kp.astype(np.float64)


def check_program(
    source_or_folder: Path | str,
    keypoints: np.ndarray | None = None,
    ee: np.ndarray | None = None,
    *,
    sandbox: Sandbox | None = None,
    config: SandboxConfig | None = None,
) -> CheckReport:
    """Compile a program (a .py/.txt file, a ReKep folder, or source text) and evaluate it once.

    Args:
        source_or_folder: A ReKep folder, a program file, or program source text.
        keypoints: (K, 3); defaults to metadata.json's init_keypoint_positions.
        ee: (3,); defaults to keypoints[0].
        sandbox: Reuse a sandbox (a fresh one is started and closed otherwise).
        config: The fresh sandbox's config (its `program_limits` also cap the parse); default `SandboxConfig()`.
    """
    config = sandbox.config if sandbox is not None else (config or SandboxConfig())
    path: Path | None = None
    metadata: dict = {}
    if isinstance(source_or_folder, Path) or (
        isinstance(source_or_folder, str) and "\n" not in source_or_folder and Path(source_or_folder).exists()
    ):
        path = Path(source_or_folder)
        if path.is_dir():
            source, metadata = import_rekep(path)
        else:
            source = _read_bounded(path, config.program_limits.max_chars)
            sibling = path.parent / "metadata.json"
            if sibling.is_file():
                metadata = json.loads(sibling.read_text())
    else:
        source = str(source_or_folder)
    program = parse_program(source, origin="import", backend="user", metadata=_program_keys(metadata),
                            limits=config.program_limits)
    if keypoints is None and metadata.get("init_keypoint_positions") is not None:
        keypoints = np.asarray(metadata["init_keypoint_positions"], dtype=np.float64)
    rows: list[CheckRow] = []
    program_error = program.program_error
    if keypoints is None:
        program_error = program_error or "no keypoints: pass --keypoints FILE or use a ReKep folder with metadata.json"
        kp = None
    else:
        kp = np.asarray(keypoints, dtype=np.float64)
        if kp.ndim != 2 or kp.shape[1] != 3 or kp.shape[0] < 1:
            raise ValueError(f"keypoints should be (K, 3) with K >= 1, got {kp.shape}")
    e = None
    if kp is not None:
        e = np.asarray(ee if ee is not None else kp[0], dtype=np.float64).reshape(3)
    result = None
    own = sandbox is None
    sb = sandbox or Sandbox(config)
    try:
        if kp is not None and program.constraints:
            result = sb.evaluate(program, e[None], kp[None], np.zeros(kp.shape[0], bool))
        layers = sb.layers
    finally:
        if own:
            sb.close()
    for i, spec in enumerate(program.constraints):
        name, doc = cap_text(spec.name, NAME_CHARS), cap_text(spec.doc, NAME_CHARS)
        if result is None:
            err = cap_text(spec.error or program_error or "not evaluated")
            rows.append(CheckRow(name, spec.scope, spec.stage, doc, None, err, None))
            continue
        v = float(result.values[0, i])
        err = result.errors.get(spec.name)
        vec = (result.per_constraint_vectorized or {}).get(spec.name)
        rows.append(CheckRow(name, spec.scope, spec.stage, doc, v if math.isfinite(v) else None,
                             None if err is None else cap_text(err), vec))
    return CheckReport(
        source_path=str(path) if path else None,
        rows=tuple(rows),
        program_error=None if program_error is None else cap_text(program_error),
        num_stages=program.num_stages,
        ee=tuple(float(x) for x in e) if e is not None else None,
        num_keypoints=0 if kp is None else int(kp.shape[0]),
        layers=layers,
    )


def _read_bounded(path: Path, max_chars: int) -> str:
    """The file's text, or (for a file too big to hold `max_chars` characters) its first bytes, which
    the parse then refuses with the cap named: a huge file is never read whole."""
    limit = 4 * max_chars + 4  # UTF-8: at most 4 bytes a character
    with path.open("rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        data = data[: max_chars + 1]
    return data.decode("utf-8", errors="replace")


def _program_keys(metadata: dict) -> dict:
    keys = ("num_stages", "grasp_keypoints", "release_keypoints", "grasp_keypoint", "stage_bounds")
    return {k: metadata[k] for k in keys if k in metadata}
