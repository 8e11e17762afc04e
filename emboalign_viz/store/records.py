"""What a session manifest records: one `StageRecord` per stage version, and the `SessionSummary`
row that `SessionStore.list` shows, with the plain-JSON form of their informational fields.

The fields are written down in ``docs/session-format.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.types import Execution, Selection, SelectionResult, Verdict


def jsonable(value: Any) -> Any:
    """Plain JSON for informational fields (params, summaries): tuples become lists, numpy becomes Python."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float) and not np.isfinite(value):
        return str(value)
    if hasattr(value, "__dataclass_fields__"):
        return jsonable({k: getattr(value, k) for k in value.__dataclass_fields__})
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


@dataclass(frozen=True)
class StageRecord:
    """One version of one stage as the manifest records it (see docs/session-format.md)."""

    stage: str
    version: int
    state: str  # "done" | "failed" | "not-run"
    backend: str
    params: dict[str, Any]
    started: str  # ISO 8601, UTC
    duration_s: float
    inputs: str | None  # fingerprint of the inputs (codec.fingerprint), for reuse decisions
    error: str | None
    type: str | None  # dataclass name of the output ("Keypoints"), None when no output
    files: tuple[str, ...]  # paths relative to the session directory
    origin: str = "run"  # "run" | "edit" | "import"
    note: str = ""
    summary: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The manifest entry (the stage is the key it is listed under, so it is left out)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "stage"}
        d["files"] = list(self.files)
        return d

    @staticmethod
    def from_dict(stage: str, d: dict[str, Any]) -> "StageRecord":
        """Read a manifest entry of ``stage``; fields this version does not know are ignored."""
        known = {k: v for k, v in d.items() if k in StageRecord.__dataclass_fields__ and k != "stage"}
        return StageRecord(stage=stage, **{**known, "files": tuple(d["files"])})


def output_summary(obj: Any) -> dict[str, Any]:
    """The few numbers `SessionStore.list` shows without loading outputs."""
    if isinstance(obj, SelectionResult):
        obj = obj.selection
    if isinstance(obj, Selection):
        return {"accepted": obj.accepted}
    if isinstance(obj, (Execution, Verdict)):
        v = obj.verdict if isinstance(obj, Execution) else obj
        return {"success": bool(v.success), "source": v.source}
    if hasattr(obj, "tracks") and isinstance(obj.tracks, tuple):
        return {"rollouts": [int(getattr(t, "rollout", -1)) for t in obj.tracks]}
    for attr in ("count", "version"):
        v = getattr(obj, attr, None)
        if isinstance(v, int) and not isinstance(v, bool):
            return {attr: v}
    return {}


@dataclass(frozen=True)
class SessionSummary:
    """One row of `SessionStore.list`."""

    session_id: str
    path: Path
    task: str | None
    created: str
    instruction: str
    accepted: int | None  # accepted rollout of the latest selection, None if none or not run
    success: bool | None  # latest verdict, None if never executed
    tags: tuple[str, ...]
    error: str | None = None  # set (and the rest empty) for a corrupt session when asked to include them

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON (path as str, tags as a list)."""
        return {"session_id": self.session_id, "path": str(self.path), "task": self.task, "created": self.created,
                "instruction": self.instruction, "accepted": self.accepted, "success": self.success,
                "tags": list(self.tags), "error": self.error}
