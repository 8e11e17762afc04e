"""The session store: a directory of sessions, one per trial (``sessions/`` in the repository by default).

A session's own directory is `emboalign_viz.store.session.Session`; the layout is written down in
``docs/session-format.md``.
"""

from __future__ import annotations

import os
import re
import secrets
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import pipeline
from emboalign_viz.store.records import SessionSummary, jsonable
from emboalign_viz.store.schema import SCHEMA_NAME, SCHEMA_VERSION, SessionError
from emboalign_viz.store.session import MANIFEST, Session
from emboalign_viz.store.validate import quick_problems
from pipeline.core.config import PipelineConfig
from pipeline.core.types import STAGES

ENV_STORE = "EMBOALIGN_SESSIONS"
DRAFT_PREFIX = ".draft-"  # a session made as a draft lives in <root>/.draft-<id> until its first stage record


def default_store_root() -> Path:
    """$EMBOALIGN_SESSIONS, else ``sessions/`` in the repository (or the current directory)."""
    env = os.environ.get(ENV_STORE)
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[2]  # emboalign_viz/store/sessions.py -> the repository root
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
               tags: Iterable[str] = (), *, task: str | None = None, draft: bool = False) -> Session:
        """Make a new session directory with an empty record list for every stage.

        Args:
            config: the pipeline parameters (stored as a dict in the manifest).
            instruction: the language instruction.
            tags: free labels, e.g. ("benchmark",).
            task: the sim task when made on the embedded tabletop; None for a real or imported scene.
            draft: make it in a hidden folder (``.draft-<id>``) that the listing ignores, renamed to its id
                when its first stage record is written (`Session.discard_draft` removes a failed start).
        """
        self.ensure_writable()
        cfg = config.to_dict() if isinstance(config, PipelineConfig) else dict(config or {})
        seed = cfg.get("seed", 0) if isinstance(cfg.get("seed", 0), int) else 0
        stamp = datetime.now(timezone.utc)
        for _ in range(100):
            sid = f"{stamp:%Y%m%d-%H%M%S}-{_slug(task or 'scene')}-s{seed}-{secrets.token_hex(2)}"
            try:
                if (self.root / sid).exists():
                    continue
                (self.root / (DRAFT_PREFIX + sid if draft else sid)).mkdir()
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
        if draft:
            return Session.start_draft(self.root / (DRAFT_PREFIX + sid), self.root / sid, manifest)
        return Session.start(self.root / sid, manifest)

    def open(self, session: str | Path) -> Session:
        """Open by id (a directory under the root) or by path."""
        p = Path(session)
        path = p if (p / MANIFEST).exists() or p.is_absolute() or len(p.parts) > 1 else self.root / p
        if not path.is_dir():
            raise SessionError(str(path), "(directory)", f"no session directory here (store root {self.root})")
        return Session.load(path)

    def check_root(self) -> None:
        """Raise SessionError when the root exists but is not a directory (a file given as --store)."""
        if self.root.exists() and not self.root.is_dir():
            raise SessionError(str(self.root), "(store root)", "expected a directory of sessions, found a file; "
                               f"pass --store DIR (or set {ENV_STORE}) to a directory")

    def list(self, include_corrupt: bool = False) -> list[SessionSummary]:
        """Summaries of the sessions under the root, newest first; corrupt or invalid ones are skipped (or flagged).

        A session is invalid when its manifest does not open, or `quick_problems` finds its observation or
        its recording unreadable or inconsistent; a flagged row keeps what the manifest says and sets
        ``error``. Hidden folders (drafts of sessions not yet started, temp folders) are never listed.

        Raises:
            SessionError: the root is a file, not a directory.
        """
        self.check_root()
        if not self.root.is_dir():
            return []
        out = []
        for d in sorted(self.root.iterdir(), reverse=True):
            if not d.is_dir() or d.name.startswith(".") or not (d / MANIFEST).exists():
                continue
            try:
                session = Session.load(d)
                row = session.summary()
                problems = quick_problems(session)
            except (SessionError, KeyError, TypeError, AttributeError, OSError) as e:
                if include_corrupt:
                    out.append(SessionSummary(d.name, d, None, "", "", None, None, (), error=str(e)))
                continue
            if problems:
                if include_corrupt:
                    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                    out.append(replace(row, error=f"invalid: {problems[0]}{more}; run `emboalign-viz session "
                                                  f"validate {d}`"))
                continue
            out.append(row)
        return out
