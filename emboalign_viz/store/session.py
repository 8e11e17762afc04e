"""One session on disk: a directory with a JSON manifest, versioned stage outputs and verdicts.

The layout and every manifest field are written down in ``docs/session-format.md``; the
machine-readable schema is `emboalign_viz.store.schema.MANIFEST_SCHEMA`. Every write is atomic
(`emboalign_viz.store.atomic`), and a stage output version is renamed into place
(`emboalign_viz.store.values`) before the manifest names it, so a crash never leaves a truncated
file or a half-written version that the manifest refers to.

One `Session` object owns a session's mutable state within a process (a lock guards the manifest);
two processes writing the same session at once is not supported.

A session made as a draft (`SessionStore.create(..., draft=True)`) lives in a hidden folder of the
store, which the listing ignores, until its first stage record is written: then the folder is
renamed to the session's id. A run that fails before its first stage leaves no session behind.
"""

from __future__ import annotations

import re
import shutil
import threading
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from emboalign_viz.store import values
from emboalign_viz.store.atomic import atomic_write_bytes, atomic_write_json, read_json
from emboalign_viz.store.records import SessionSummary, StageRecord, jsonable, output_summary
from emboalign_viz.store.schema import (
    NAME_PATTERN,
    ORIGINS,
    STATES,
    VERDICT_SOURCES,
    SessionError,
    check_manifest,
)
from pipeline.core.config import PipelineConfig
from pipeline.core.types import STAGES, Verdict

MANIFEST = "manifest.json"
RECORDING = "recording.rrd"
EVAL_ONLY = "eval_only"
EVAL_ONLY_README = (
    "# Evaluation only\n\nGround truth of the embedded simulator (world spec, defect labels, per-frame "
    "poses, rendered depth). The pipeline never reads this folder; only evaluation and reports do.\n"
)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


class Session:
    """An open session directory. Create with `SessionStore.create` / `SessionStore.open`."""

    def __init__(self, path: Path, manifest: dict[str, Any]) -> None:
        self.path = Path(path)
        self.manifest = manifest
        self._lock = threading.RLock()
        self._publish_to: Path | None = None  # a draft's final directory (renamed there on the first stage record)

    @staticmethod
    def start(path: Path, manifest: dict[str, Any]) -> "Session":
        """A new session in the (existing, empty) directory ``path``: writes its first manifest."""
        session = Session(path, manifest)
        session._write_manifest()
        return session

    @staticmethod
    def start_draft(draft: Path, final: Path, manifest: dict[str, Any]) -> "Session":
        """A new session in the hidden directory ``draft``, renamed to ``final`` on its first stage record."""
        session = Session.start(draft, manifest)
        session._publish_to = Path(final)
        return session

    @property
    def is_draft(self) -> bool:
        """Whether the session still lives in its hidden draft folder (no stage record written yet)."""
        return self._publish_to is not None

    def _publish(self) -> None:
        """A draft's first stage record is written: rename its folder to the session id."""
        if self._publish_to is None:
            return
        try:
            self._publish_to.parent.mkdir(parents=True, exist_ok=True)
            self.path.rename(self._publish_to)
        except OSError as e:
            raise SessionError(str(self._publish_to), "(directory)",
                               f"could not move the new session out of its draft folder {self.path}: "
                               f"{e.strerror or e}") from None
        self.path, self._publish_to = self._publish_to, None

    def discard_draft(self) -> bool:
        """Remove a draft that never got a stage record (a failed start); True when one was removed."""
        if self._publish_to is None:
            return False
        shutil.rmtree(self.path, ignore_errors=True)
        return True

    @staticmethod
    def load(path: Path) -> "Session":
        """Open a session directory, checking its manifest against the schema."""
        path = Path(path)
        label = str(path / MANIFEST)
        manifest = read_json(path / MANIFEST, label)
        problems = check_manifest(manifest, label)
        if problems:
            more = f" (and {len(problems) - 1} more problem(s); run `emboalign-viz session validate {path}`)" \
                if len(problems) > 1 else ""
            raise SessionError(problems[0].file, problems[0].field, problems[0].message + more)
        return Session(path, manifest)

    @property
    def session_id(self) -> str:
        """The directory name, as the manifest records it."""
        return self.manifest["session_id"]

    @property
    def recording_path(self) -> Path:
        """Where the session's Rerun recording goes."""
        return self.path / RECORDING

    @property
    def config(self) -> PipelineConfig:
        """The session's current pipeline parameters; a malformed config is a SessionError."""
        try:
            return PipelineConfig.from_dict(self.manifest["config"])
        except (TypeError, ValueError) as e:
            raise SessionError(str(self.path / MANIFEST), "config", str(e)) from None

    def set_config(self, config: PipelineConfig) -> None:
        """Store edited parameters (eps, lambda, ...) as the session's config; the first one is kept too."""
        self.manifest.setdefault("config_initial", self.manifest["config"])
        self.manifest["config"] = config.to_dict()
        self._write_manifest()

    def set_backends(self, choice: dict[str, str]) -> None:
        """Store which backend runs each stage (`pipeline.graph.backends.BackendChoice.to_dict()`)."""
        self.manifest["backends"] = dict(choice)
        self._write_manifest()

    @property
    def backends(self) -> dict[str, str]:
        """The stored backend choice ({} when every stage used its embedded backend)."""
        return dict(self.manifest.get("backends") or {})

    def _write_manifest(self) -> None:
        atomic_write_json(self.path / MANIFEST, self.manifest)

    def _check_stage(self, stage: str) -> None:
        if stage not in STAGES:
            raise ValueError(f"stage: unknown stage {stage!r}; expected one of {', '.join(STAGES)}")

    # ---- records ------------------------------------------------------------------------------

    def records(self, stage: str) -> list[StageRecord]:
        """Every recorded version of a stage, oldest first."""
        self._check_stage(stage)
        return [StageRecord.from_dict(stage, r) for r in self.manifest["stages"][stage]]

    def latest_record(self, stage: str, state: str | None = None) -> StageRecord | None:
        """The newest record of a stage (of the given state, if one is given), or None."""
        recs = [r for r in self.records(stage) if state is None or r.state == state]
        return recs[-1] if recs else None

    def record(self, stage: str, version: int) -> StageRecord:
        """The record of one version of a stage; a version the manifest lacks is a SessionError."""
        for r in self.records(stage):
            if r.version == version:
                return r
        raise SessionError(str(self.path / MANIFEST), f"stages.{stage}", f"no version {version}")

    def _next_version(self, stage: str) -> int:
        used = [r["version"] for r in self.manifest["stages"][stage]]
        folder = self.path / stage
        if folder.is_dir():
            used += [int(m.group(1)) for p in folder.iterdir() if (m := re.fullmatch(r"v(\d+)", p.name))]
        return max(used, default=0) + 1

    def save_output(
        self, stage: str, obj: Any = None, *, backend: str = "", params: dict[str, Any] | None = None,
        started: str | None = None, duration_s: float = 0.0, inputs: str | None = None,
        state: str = "done", error: str | None = None, origin: str = "run", note: str = "",
    ) -> StageRecord:
        """Append a new version of a stage; earlier versions stay on disk and in the manifest.

        Args:
            stage: one of `pipeline.core.types.STAGES`.
            obj: the stage output (any value `codec` stores); None for a "failed" or "not-run" record.
            backend: which backend produced it, e.g. "embedded:sim-tabletop".
            params: the stage's parameters, stored as plain JSON (informational).
            started: ISO 8601 start time (default: now); duration_s: wall time of the stage.
            inputs: fingerprint of the stage inputs (`codec.fingerprint`), None if unknown.
            state: "done" | "failed" | "not-run"; error: the failure message.
            origin: "run" | "edit" (a user edit, e.g. keypoints or a constraint program) | "import".
        """
        self._check_stage(stage)
        if state not in STATES:
            raise ValueError(f"state: expected one of {STATES}, got {state!r}")
        if origin not in ORIGINS:
            raise ValueError(f"origin: expected one of {ORIGINS}, got {origin!r}")
        if (obj is None) != (state != "done"):
            raise ValueError("save_output: a 'done' record needs an output; 'failed'/'not-run' records take none.")
        files: list[str] = []
        with self._lock:
            version = self._next_version(stage)
            if obj is not None:
                names = values.write_version(self.path / stage, stage, version, obj)
                files = [f"{stage}/v{version}/{n}" for n in names]
            rec = StageRecord(
                stage=stage, version=version, state=state, backend=backend, params=jsonable(params or {}),
                started=started or _now(), duration_s=float(duration_s), inputs=inputs, error=error,
                type=None if obj is None else type(obj).__name__, files=tuple(files), origin=origin,
                note=note, summary=jsonable(output_summary(obj)) if obj is not None else {},
            )
            self.manifest["stages"][stage].append(rec.to_dict())
            self._write_manifest()
            self._publish()
        return rec

    def load_output(self, stage: str, version: int | None = None) -> Any:
        """The output of a stage version (default: the newest "done" one), equal to what was saved."""
        self._check_stage(stage)
        rec = self.latest_record(stage, "done") if version is None else self.record(stage, version)
        if rec is None:
            raise SessionError(str(self.path / MANIFEST), f"stages.{stage}", "no completed version to load")
        if rec.state != "done":
            raise SessionError(str(self.path / MANIFEST), f"stages.{stage}[v{rec.version}]",
                               f"state is {rec.state!r}; only 'done' versions have an output")
        return values.load_version(self.path / stage / f"v{rec.version}", expected_type=rec.type)

    # ---- verdicts -----------------------------------------------------------------------------

    def add_verdict(self, verdict: Verdict, *, author: str = "", trajectory_version: int | None = None) -> int:
        """Append a verdict (kinematic sim, simulated controller, real robot or human); returns its index."""
        if verdict.source not in VERDICT_SOURCES:
            raise ValueError(f"verdict.source: expected one of {VERDICT_SOURCES}, got {verdict.source!r}")
        with self._lock:
            index = len(self.manifest["verdicts"]) + 1
            rel = self._save_value("verdicts", f"{index:03d}", verdict)
            self.manifest["verdicts"].append({
                "index": index, "source": verdict.source, "success": bool(verdict.success),
                "reason": verdict.reason, "recorded": _now(), "file": rel, "author": author,
                "trajectory_version": trajectory_version,
            })
            self._write_manifest()
        return index

    def verdicts(self) -> list[Verdict]:
        """Every verdict, oldest first."""
        return [self.load_value(v["file"]) for v in self.manifest["verdicts"]]

    # ---- evaluation-only data -----------------------------------------------------------------

    def save_eval_only(self, name: str, data: dict[str, Any]) -> None:
        """Store simulator ground truth under eval_only/ (the pipeline never reads it); replaces `name`."""
        if not re.match(NAME_PATTERN, name):
            raise ValueError(f"eval-only name {name!r}: expected letters, digits, '_' or '-'")
        with self._lock:
            folder = self.path / EVAL_ONLY
            folder.mkdir(exist_ok=True)
            if not (folder / "README.md").exists():
                atomic_write_bytes(folder / "README.md", EVAL_ONLY_README.encode())
            self._save_value(EVAL_ONLY, name, data)
            if name not in self.manifest["eval_only"]:
                self.manifest["eval_only"].append(name)
                self._write_manifest()

    def load_eval_only(self, name: str) -> dict[str, Any]:
        """Evaluation-only data stored under ``name``; a name the manifest lacks is a SessionError."""
        if name not in self.manifest["eval_only"]:
            raise SessionError(str(self.path / MANIFEST), "eval_only", f"no evaluation-only entry {name!r}")
        return self.load_value(f"{EVAL_ONLY}/{name}.json")

    # ---- small values and text ----------------------------------------------------------------

    def _save_value(self, subdir: str, stem: str, value: Any) -> str:
        """``<subdir>/<stem>.json`` (+ ``<stem>.npz``) for a value without side files; returns the json path."""
        values.write_value(self.path / subdir, stem, value)
        return f"{subdir}/{stem}.json"

    def load_value(self, rel: str) -> Any:
        """Load a small value (a verdict, evaluation-only data) by its path in the session."""
        return values.load_value(self._resolve(rel))

    def _resolve(self, rel: str) -> Path:
        path = (self.path / rel).resolve()
        if self.path.resolve() not in path.parents:
            raise ValueError(f"path {rel!r} leaves the session directory")
        return path

    def save_text(self, rel: str, text: str) -> Path:
        """Write a text file inside the session (atomic); creates parent folders."""
        path = self._resolve(rel)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, text.encode("utf-8"))
        return path

    def save_json(self, rel: str, obj: Any) -> Path:
        """Write a JSON file inside the session (atomic, strict JSON); creates parent folders."""
        path = self._resolve(rel)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, obj)
        return path

    def load_text(self, rel: str) -> str:
        """A text file inside the session; a missing one is a SessionError."""
        try:
            return self._resolve(rel).read_text("utf-8")
        except FileNotFoundError:
            raise SessionError(str(self.path / rel), "(file)", "file is missing") from None

    def load_json(self, rel: str) -> Any:
        """A JSON file inside the session; a missing or malformed one is a SessionError."""
        return read_json(self._resolve(rel), str(self.path / rel))

    def set_recording(self, rel: str | None = RECORDING) -> None:
        """Name the Rerun recording in the manifest, once the runner or the app has written it."""
        with self._lock:
            self.manifest["recording"] = rel
            self._write_manifest()

    def set_camera_framed(self, camera_framed: bool) -> None:
        """Record whether the scene is camera-framed (an import without extrinsics: not dispatchable yet)."""
        with self._lock:
            self.manifest["camera_framed"] = bool(camera_framed)
            self._write_manifest()

    def summary(self) -> SessionSummary:
        """This session's row in `SessionStore.list`."""
        sel = self.latest_record("selection", "done")
        verdicts = self.manifest["verdicts"]
        ex = self.latest_record("execute", "done")
        success = verdicts[-1]["success"] if verdicts else (ex.summary.get("success") if ex else None)
        return SessionSummary(
            session_id=self.session_id, path=self.path, task=self.manifest["task"],
            created=self.manifest["created"], instruction=self.manifest["instruction"],
            accepted=sel.summary.get("accepted") if sel else None,
            success=success, tags=tuple(self.manifest["tags"]),
        )
