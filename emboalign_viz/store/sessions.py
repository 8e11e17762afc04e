"""Sessions on disk: one directory per trial, a JSON manifest, versioned stage outputs.

The layout and every manifest field are written down in ``docs/session-format.md``; the
machine-readable schema is `emboalign_viz.store.schema.MANIFEST_SCHEMA`. Every write is atomic (a temp
file in the same directory, fsync, ``os.replace``); a stage output version is written into a temp
folder that is renamed into place before the manifest names it, so a crash never leaves a
truncated file or a half-written version that the manifest refers to.

One `Session` object owns a session's mutable state within a process (a lock guards the manifest);
two processes writing the same session at once is not supported.
"""

from __future__ import annotations

import io
import json
import os
import re
import secrets
import shutil
import threading
import zipfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

import pipeline
from emboalign_viz.store import codec
from emboalign_viz.store.schema import (
    NAME_PATTERN, OUTPUT_SCHEMA_NAME, SCHEMA_NAME, SCHEMA_VERSION, STATES, ORIGINS, VERDICT_SOURCES,
    Problem, SessionError, check_manifest,
)
from pipeline.core.config import PipelineConfig
from pipeline.core.types import STAGES, Execution, Selection, SelectionResult, Verdict

ENV_STORE = "EMBOALIGN_SESSIONS"
MANIFEST = "manifest.json"
RECORDING = "recording.rrd"
EVAL_ONLY = "eval_only"
EVAL_ONLY_README = (
    "# Evaluation only\n\nGround truth of the embedded simulator (world spec, defect labels, per-frame "
    "poses, rendered depth). The pipeline never reads this folder; only evaluation and reports do.\n"
)

# ----------------------------------------------------------------------------------------------
# Atomic file IO
# ----------------------------------------------------------------------------------------------


def atomic_write(path: Path, write: Callable[[Any], None]) -> None:
    """Write a file atomically: ``write(fileobj)`` fills a temp file that then replaces ``path``.

    If ``write`` raises, the temp file is removed and any existing ``path`` is left untouched.
    """
    path = Path(path)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path: Path, obj: Any) -> None:
    """Strict JSON (no NaN), indented; the text is built before the file is touched."""
    data = (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode("utf-8")
    atomic_write_bytes(path, data)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, allow_pickle=False, **arrays)
    return buf.getvalue()


def read_json(path: Path, label: str) -> Any:
    """Load a JSON file; a missing or malformed file is a SessionError naming ``label``."""
    try:
        return json.loads(Path(path).read_text("utf-8"))
    except FileNotFoundError:
        raise SessionError(label, "(file)", "file is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SessionError(label, "(file)", f"not valid JSON: {e}") from None


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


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


# ----------------------------------------------------------------------------------------------
# Records
# ----------------------------------------------------------------------------------------------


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
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "stage"}
        d["files"] = list(self.files)
        return d

    @staticmethod
    def from_dict(stage: str, d: dict[str, Any]) -> "StageRecord":
        known = {k: v for k, v in d.items() if k in StageRecord.__dataclass_fields__ and k != "stage"}
        return StageRecord(stage=stage, **{**known, "files": tuple(d["files"])})


def _summary(obj: Any) -> dict[str, Any]:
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


# ----------------------------------------------------------------------------------------------
# Session
# ----------------------------------------------------------------------------------------------


class Session:
    """An open session directory. Create with `SessionStore.create` / `SessionStore.open`."""

    def __init__(self, path: Path, manifest: dict[str, Any]) -> None:
        self.path = Path(path)
        self.manifest = manifest
        self._lock = threading.RLock()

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
        return self.manifest["session_id"]

    @property
    def recording_path(self) -> Path:
        return self.path / RECORDING

    @property
    def config(self) -> PipelineConfig:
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
                files = self._write_version(stage, version, obj)
            rec = StageRecord(
                stage=stage, version=version, state=state, backend=backend, params=jsonable(params or {}),
                started=started or _now(), duration_s=float(duration_s), inputs=inputs, error=error,
                type=None if obj is None else type(obj).__name__, files=tuple(files), origin=origin,
                note=note, summary=jsonable(_summary(obj)) if obj is not None else {},
            )
            self.manifest["stages"][stage].append(rec.to_dict())
            self._write_manifest()
        return rec

    def _write_version(self, stage: str, version: int, obj: Any) -> list[str]:
        tree, arrays, side = codec.encode(obj)  # everything in memory before any file is touched
        folder = self.path / stage
        folder.mkdir(exist_ok=True)
        rel = f"{stage}/v{version}"
        doc = {
            "schema": OUTPUT_SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "stage": stage,
            "version": version, "type": type(obj).__name__, "arrays": "arrays.npz" if arrays else None,
            "files": sorted(side), "value": tree,
        }
        tmp = folder / f".v{version}.tmp-{secrets.token_hex(4)}"
        tmp.mkdir()
        try:
            names = ["output.json"]
            atomic_write_json(tmp / "output.json", doc)
            if arrays:
                atomic_write_bytes(tmp / "arrays.npz", _npz_bytes(arrays))
                names.append("arrays.npz")
            for name, data in side.items():
                atomic_write_bytes(tmp / name, data)
                names.append(name)
            os.rename(tmp, folder / f"v{version}")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _fsync_dir(folder)
        return [f"{rel}/{n}" for n in names]

    def load_output(self, stage: str, version: int | None = None) -> Any:
        """The output of a stage version (default: the newest "done" one), equal to what was saved."""
        self._check_stage(stage)
        rec = self.latest_record(stage, "done") if version is None else self.record(stage, version)
        if rec is None:
            raise SessionError(str(self.path / MANIFEST), f"stages.{stage}", "no completed version to load")
        if rec.state != "done":
            raise SessionError(str(self.path / MANIFEST), f"stages.{stage}[v{rec.version}]",
                               f"state is {rec.state!r}; only 'done' versions have an output")
        return self._load_dir(self.path / stage / f"v{rec.version}", expected_type=rec.type)

    def _load_dir(self, folder: Path, expected_type: str | None = None) -> Any:
        label = str(folder / "output.json")
        doc = read_json(folder / "output.json", label)
        if not isinstance(doc, dict) or "value" not in doc:
            raise SessionError(label, "value", "expected an object with a 'value' field")
        if not isinstance(doc.get("schema_version"), int) or doc["schema_version"] > SCHEMA_VERSION:
            raise SessionError(label, "schema_version",
                               f"expected an integer <= {SCHEMA_VERSION}, got {doc.get('schema_version')!r}")
        if expected_type is not None and doc.get("type") != expected_type:
            raise SessionError(label, "type", f"expected {expected_type} (as the manifest says), got {doc.get('type')!r}")
        npz = doc.get("arrays")
        if npz not in (None, "arrays.npz"):
            raise SessionError(label, "arrays", f"expected 'arrays.npz' or null, got {npz!r}")
        return decode_value(doc["value"], folder, label, npz)

    # ---- verdicts -----------------------------------------------------------------------------

    def add_verdict(self, verdict: Verdict, *, author: str = "", trajectory_version: int | None = None) -> int:
        """Append a verdict (kinematic sim, simulated controller, real robot or human); returns its index."""
        if verdict.source not in VERDICT_SOURCES:
            raise ValueError(f"verdict.source: expected one of {VERDICT_SOURCES}, got {verdict.source!r}")
        with self._lock:
            index = len(self.manifest["verdicts"]) + 1
            rel = self._save_value_files("verdicts", f"{index:03d}", verdict)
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
            self._save_value_files(EVAL_ONLY, name, data)
            if name not in self.manifest["eval_only"]:
                self.manifest["eval_only"].append(name)
                self._write_manifest()

    def load_eval_only(self, name: str) -> dict[str, Any]:
        if name not in self.manifest["eval_only"]:
            raise SessionError(str(self.path / MANIFEST), "eval_only", f"no evaluation-only entry {name!r}")
        return self.load_value(f"{EVAL_ONLY}/{name}.json")

    # ---- small values and text ----------------------------------------------------------------

    def _save_value_files(self, subdir: str, stem: str, value: Any) -> str:
        """``<subdir>/<stem>.json`` (+ ``<stem>.npz``) for a value without side files; returns the json path."""
        tree, arrays, _ = codec.encode(value, side_files=False)
        folder = self.path / subdir
        folder.mkdir(exist_ok=True)
        doc = {"schema": OUTPUT_SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "type": type(value).__name__,
               "arrays": f"{stem}.npz" if arrays else None, "files": [], "value": tree}
        if arrays:
            atomic_write_bytes(folder / f"{stem}.npz", _npz_bytes(arrays))
        atomic_write_json(folder / f"{stem}.json", doc)
        return f"{subdir}/{stem}.json"

    def load_value(self, rel: str) -> Any:
        """Load a value written by `_save_value_files` (verdicts, eval-only data)."""
        path = self._resolve(rel)
        doc = read_json(path, str(path))
        if not isinstance(doc, dict) or "value" not in doc:
            raise SessionError(str(path), "value", "expected an object with a 'value' field")
        npz = doc.get("arrays")
        if npz is not None and (not isinstance(npz, str) or "/" in npz):
            raise SessionError(str(path), "arrays", f"expected an .npz name in the same folder or null, got {npz!r}")
        return decode_value(doc["value"], path.parent, str(path), npz)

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
        path = self._resolve(rel)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, obj)
        return path

    def load_text(self, rel: str) -> str:
        try:
            return self._resolve(rel).read_text("utf-8")
        except FileNotFoundError:
            raise SessionError(str(self.path / rel), "(file)", "file is missing") from None

    def load_json(self, rel: str) -> Any:
        return read_json(self._resolve(rel), str(self.path / rel))

    def set_recording(self, rel: str | None = RECORDING) -> None:
        """Name the Rerun recording in the manifest (`rerun_log.open_session_recording` calls this)."""
        with self._lock:
            self.manifest["recording"] = rel
            self._write_manifest()

    def set_camera_framed(self, camera_framed: bool) -> None:
        with self._lock:
            self.manifest["camera_framed"] = bool(camera_framed)
            self._write_manifest()

    def summary(self) -> SessionSummary:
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


def decode_value(tree: Any, folder: Path, json_label: str, npz_name: str | None) -> Any:
    """Decode a JSON tree whose arrays live in ``folder/npz_name`` and side files in ``folder``."""
    npz_label = str(Path(json_label).parent / (npz_name or "arrays.npz"))
    npz = None
    if npz_name:
        try:
            npz = np.load(folder / npz_name, allow_pickle=False)
        except FileNotFoundError:
            raise SessionError(npz_label, "(file)", "array file is missing") from None
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise SessionError(npz_label, "(file)", f"not a readable .npz: {e}") from None

    def arrays(key: str) -> np.ndarray:
        if npz is None or key not in npz.files:
            raise KeyError(key)
        try:
            return npz[key]
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise SessionError(npz_label, key, f"array unreadable: {e}") from None

    def read_file(name: str) -> bytes:
        return (folder / name).read_bytes()

    try:
        return codec.Decoder(json_label, arrays, npz_label, read_file).decode(tree)
    finally:
        if npz is not None:
            npz.close()


# ----------------------------------------------------------------------------------------------
# Store
# ----------------------------------------------------------------------------------------------


def default_store_root() -> Path:
    """$EMBOALIGN_SESSIONS, else ``sessions/`` in the repository (or the current directory)."""
    env = os.environ.get(ENV_STORE)
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[2]
    return (repo if (repo / "pyproject.toml").exists() else Path.cwd()) / "sessions"


def _slug(text: str) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")
    return s or "scene"


class SessionStore:
    """A directory of sessions. Nothing is created until the first `create`."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = Path(root) if root is not None else default_store_root()

    def ensure_writable(self) -> None:
        """Create the root if needed; raise SessionError naming it if sessions cannot be written there."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".write-probe-{secrets.token_hex(4)}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            raise SessionError(str(self.root), "(store root)",
                               f"the session store is not writable ({e.strerror or e}); pass --store DIR "
                               f"or set {ENV_STORE} to a writable directory") from None

    def create(self, config: PipelineConfig | dict[str, Any] | None, instruction: str,
               tags: Iterable[str] = (), *, task: str | None = None) -> Session:
        """Make a new session directory with an empty record list for every stage.

        Args:
            config: the pipeline parameters (stored as a dict in the manifest).
            instruction: the language instruction.
            tags: free labels, e.g. ("benchmark",).
            task: the sim task when made on the embedded tabletop; None for a real or imported scene.
        """
        self.ensure_writable()
        cfg = config.to_dict() if isinstance(config, PipelineConfig) else dict(config or {})
        seed = cfg.get("seed", 0) if isinstance(cfg.get("seed", 0), int) else 0
        stamp = datetime.now(timezone.utc)
        for _ in range(100):
            sid = f"{stamp:%Y%m%d-%H%M%S}-{_slug(task or 'scene')}-s{seed}-{secrets.token_hex(2)}"
            try:
                (self.root / sid).mkdir()
                break
            except FileExistsError:
                continue
        else:
            raise SessionError(str(self.root), "(store root)", "could not pick a free session id")
        manifest = {
            "schema": SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "session_id": sid,
            "created": stamp.isoformat(timespec="milliseconds"), "instruction": instruction, "task": task,
            "tags": list(tags), "config": jsonable(cfg), "camera_framed": False,
            "stages": {s: [] for s in STAGES}, "verdicts": [], "eval_only": [], "recording": None,
            "pipeline_version": pipeline.__version__,
        }
        session = Session(self.root / sid, manifest)
        session._write_manifest()
        return session

    def open(self, session: str | Path) -> Session:
        """Open by id (a directory under the root) or by path."""
        p = Path(session)
        path = p if (p / MANIFEST).exists() or p.is_absolute() or len(p.parts) > 1 else self.root / p
        if not path.is_dir():
            raise SessionError(str(path), "(directory)", f"no session directory here (store root {self.root})")
        return Session.load(path)

    def list(self, include_corrupt: bool = False) -> list[SessionSummary]:
        """Summaries of the sessions under the root, newest first; corrupt ones are skipped (or flagged)."""
        if not self.root.is_dir():
            return []
        out = []
        for d in sorted(self.root.iterdir(), reverse=True):
            if not d.is_dir() or d.name.startswith(".") or not (d / MANIFEST).exists():
                continue
            try:
                out.append(Session.load(d).summary())
            except (SessionError, KeyError, TypeError, AttributeError, OSError) as e:
                if include_corrupt:
                    out.append(SessionSummary(d.name, d, None, "", "", None, None, (), error=str(e)))
        return out


# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------


def validate_session(path: Path | str) -> list[Problem]:
    """Check a session directory: the manifest against the schema, and that every referenced file loads."""
    path = Path(path)
    label = MANIFEST
    try:
        manifest = read_json(path / MANIFEST, label)
    except SessionError as e:
        return [Problem(e.file, e.field, e.message)]
    problems = check_manifest(manifest, label)
    if problems:
        return problems
    session = Session(path, manifest)
    for stage in STAGES:
        for rec in session.records(stage):
            for f in rec.files:
                if not (path / f).is_file():
                    problems.append(Problem(f, "(file)", f"missing (listed by stages.{stage} v{rec.version})"))
            if rec.state == "done":
                problems.extend(_try_load(path, lambda: session.load_output(stage, rec.version)))
    for v in manifest["verdicts"]:
        problems.extend(_try_load(path, lambda: session.load_value(v["file"])))
    for name in manifest["eval_only"]:
        problems.extend(_try_load(path, lambda: session.load_eval_only(name)))
    if manifest["recording"] and not (path / manifest["recording"]).is_file():
        problems.append(Problem(label, "recording", f"names {manifest['recording']}, which is missing"))
    try:
        session.config
    except SessionError as e:
        problems.append(Problem(label, e.field, e.message))
    return problems


def _try_load(root: Path, fn: Callable[[], Any]) -> list[Problem]:
    """Run a loader; a SessionError becomes a Problem with its file relative to the session."""
    try:
        fn()
    except SessionError as e:
        file = e.file
        prefix = str(root) + os.sep
        return [Problem(file[len(prefix):] if file.startswith(prefix) else file, e.field, e.message)]
    except ValueError as e:
        return [Problem(MANIFEST, "(reference)", str(e))]
    return []


def validate_main(path: str | Path, out: Callable[[str], None] = print) -> int:
    """`emboalign-viz session validate DIR`: print each problem as FILE: FIELD: message; 0 valid, 1 invalid."""
    problems = validate_session(path)
    for p in problems:
        out(str(p))
    if not problems:
        out(f"{path}: valid ({SCHEMA_NAME} v{SCHEMA_VERSION})")
    return 1 if problems else 0
