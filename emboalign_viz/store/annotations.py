"""Human annotations of trials: an append-only SQLite table in the session store's root.

One file, ``<store>/annotations.sqlite``, shared by every browser and process that opens the store.
Rows are only ever inserted (triggers refuse UPDATE and DELETE); the current label of a session by
an author is that author's newest row, so relabelling keeps the history. Each row records the
constraint version and the pipeline parameters it was made against, so the UI can mark a label
that predates a later edit (`AnnotationStore.is_outdated`).

The same file holds the bookmarks (``bookmarks.py``, schema version 2). The format is written down
in ``docs/annotations.md``. The schema version is ``PRAGMA user_version``; an older file is migrated
in place, a file from a newer version is refused with a message that says to upgrade.

Connections: one per call (sqlite3 connections are cheap; this keeps the store safe to call from
the app's thread pool and from several processes at once). WAL mode lets readers run while one
writer appends; writers wait for each other up to `BUSY_TIMEOUT_S`.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections import Counter
from contextlib import closing, contextmanager
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from emboalign_viz.store.bookmarks import BOOKMARKS_MIGRATION, BookmarksMixin
from emboalign_viz.store.fields import FieldError, check_moment, check_owner

DB_NAME = "annotations.sqlite"
SCHEMA_VERSION = 2
BUSY_TIMEOUT_S = 30.0

OUTCOMES: tuple[str, ...] = ("success", "failure")
FAILURE_MODES: tuple[str, ...] = (
    "video-generation-quality", "vlm-keypoint-referring", "retargeting-failure", "depth-estimation", "other",
)
FAILURE_MODE_LABELS: dict[str, str] = {
    "video-generation-quality": "Video generation quality",
    "vlm-keypoint-referring": "VLM keypoint referring",
    "retargeting-failure": "Retargeting failure",
    "depth-estimation": "Depth estimation",
    "other": "Other",
}
MAX_NOTE_SUGGESTIONS = 20

_COLUMNS = ("id", "session_id", "author", "created", "outcome", "failure_mode", "rollout", "frame", "note",
            "constraint_version", "params_json")


def _sql_list(values: Iterable[str]) -> str:
    """A SQL list literal of fixed identifiers (only for the constant enums above, never user input)."""
    return ", ".join("'" + v + "'" for v in values)


# Schema migrations: _MIGRATIONS[v] takes a file at user_version v to v + 1.
_MIGRATIONS: tuple[str, ...] = (
    f"""
    CREATE TABLE annotations (
        id                 INTEGER PRIMARY KEY AUTOINCREMENT,
        session_id         TEXT    NOT NULL CHECK (session_id <> ''),
        author             TEXT    NOT NULL CHECK (author <> ''),
        created            TEXT    NOT NULL,
        outcome            TEXT    NOT NULL CHECK (outcome IN ({_sql_list(OUTCOMES)})),
        failure_mode       TEXT    CHECK (failure_mode IS NULL OR failure_mode IN ({_sql_list(FAILURE_MODES)})),
        rollout            INTEGER CHECK (rollout IS NULL OR rollout >= 0),
        frame              INTEGER CHECK (frame IS NULL OR frame >= 0),
        note               TEXT    NOT NULL DEFAULT '',
        constraint_version INTEGER,
        params_json        TEXT    NOT NULL DEFAULT '{{}}',
        CHECK (outcome = 'failure' OR failure_mode IS NULL)
    );
    CREATE INDEX annotations_by_session ON annotations (session_id, author, id);
    CREATE TRIGGER annotations_no_update BEFORE UPDATE ON annotations
        BEGIN SELECT RAISE(ABORT, 'annotations are append-only: add a new row instead'); END;
    CREATE TRIGGER annotations_no_delete BEFORE DELETE ON annotations
        BEGIN SELECT RAISE(ABORT, 'annotations are append-only: nothing is deleted'); END;
    """,
    BOOKMARKS_MIGRATION,  # 1 -> 2: the bookmarks table
)
assert len(_MIGRATIONS) == SCHEMA_VERSION


class AnnotationError(FieldError):
    """A bad annotation field (``field`` names it) or an unreadable annotation file."""


@dataclass(frozen=True)
class Annotation:
    """One label of one trial (session) by one author.

    ``id`` and ``created`` are set by `AnnotationStore.add`; leave them None when making one.
    """

    session_id: str
    author: str
    outcome: str  # "success" | "failure"
    failure_mode: str | None = None  # one of FAILURE_MODES; None when outcome is "success" (or not known)
    rollout: int | None = None  # the rollout concerned (index into the session's rollouts)
    frame: int | None = None  # the frame concerned (0-based)
    note: str = ""
    constraint_version: int | None = None  # the constraints stage version the label was made against
    params: Mapping[str, Any] = field(default_factory=dict)  # PipelineConfig.to_dict() it was made against
    id: int | None = None
    created: str | None = None  # ISO 8601, UTC

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON."""
        d = asdict(self)
        d["params"] = dict(self.params)
        return d


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _params_json(params: Any) -> str:
    """Canonical JSON of a parameter dict (sorted keys, tuples as lists) for storage and comparison."""
    if hasattr(params, "to_dict"):
        params = params.to_dict()
    if not isinstance(params, Mapping):
        raise AnnotationError("params", f"expected a dict (PipelineConfig.to_dict()), got {type(params).__name__}")
    try:
        return json.dumps(params, sort_keys=True, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as e:
        raise AnnotationError("params", f"must be plain JSON ({e})") from None


def validate(a: Annotation) -> Annotation:
    """Check every field; returns the annotation with its author and note stripped.

    Raises:
        AnnotationError: naming the field and the allowed values.
    """
    check_owner(AnnotationError, a.session_id, a.author, "an annotation")
    if a.outcome not in OUTCOMES:
        raise AnnotationError("outcome", f"expected one of {', '.join(OUTCOMES)}, got {a.outcome!r}")
    if a.failure_mode is not None and a.failure_mode not in FAILURE_MODES:
        raise AnnotationError("failure_mode", f"unknown failure mode {a.failure_mode!r}; expected one of "
                                              f"{', '.join(FAILURE_MODES)} (or None)")
    if a.outcome == "success" and a.failure_mode is not None:
        raise AnnotationError("failure_mode", f"a successful trial has no failure mode (got {a.failure_mode!r}); "
                                              "set outcome='failure' or failure_mode=None")
    check_moment(AnnotationError, a.rollout, a.frame, a.constraint_version)
    if not isinstance(a.note, str):
        raise AnnotationError("note", f"expected text, got {type(a.note).__name__}")
    if a.created is not None:
        try:
            datetime.fromisoformat(a.created)
        except (TypeError, ValueError):
            raise AnnotationError("created", f"expected an ISO 8601 date-time or None, got {a.created!r}") from None
    _params_json(a.params)
    return Annotation(**{**a.__dict__, "author": a.author.strip(), "session_id": a.session_id.strip(),
                         "note": a.note.strip()})


def _row(row: Sequence[Any]) -> Annotation:
    d = dict(zip(_COLUMNS, row))
    params = json.loads(d.pop("params_json") or "{}")
    return Annotation(params=params, **d)


class AnnotationStore(BookmarksMixin):
    """The annotations and bookmarks of one session store (``<root>/annotations.sqlite``).

    Safe to share between threads and to open several times on the same file (other browsers,
    other processes): every call opens its own connection. Reading a store with no file yet
    returns empty results and creates nothing; the first `add` creates the file.
    """

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.path = self.root / DB_NAME
        self._init_lock = threading.Lock()
        self._ready = False

    # ---- connections --------------------------------------------------------------------------

    def _connect(self) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.Error as e:
            raise AnnotationError(str(self.path), f"cannot open the annotation database ({e})") from None
        conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        return conn

    def _ensure_schema(self, conn: sqlite3.Connection) -> None:
        if self._ready:
            return
        with self._init_lock:
            if self._ready:
                return
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise AnnotationError(str(self.path), f"schema version {version} is newer than this emboalign-viz "
                                                      f"knows ({SCHEMA_VERSION}); upgrade emboalign-viz")
            if version < SCHEMA_VERSION:
                conn.execute("PRAGMA journal_mode = WAL")
                conn.execute("BEGIN IMMEDIATE")
                try:
                    # Re-read inside the write lock: another process may have migrated meanwhile.
                    version = conn.execute("PRAGMA user_version").fetchone()[0]
                    for v in range(version, SCHEMA_VERSION):
                        for statement in _split_sql(_MIGRATIONS[v]):
                            conn.execute(statement)
                        conn.execute(f"PRAGMA user_version = {v + 1}")
                    conn.execute("COMMIT")
                except BaseException:
                    conn.execute("ROLLBACK")
                    raise
            self._ready = True

    @contextmanager
    def _reader(self) -> Iterator[sqlite3.Connection | None]:
        """A connection for reading, or None when there is no database file yet."""
        if not self.path.exists():
            yield None
            return
        with closing(self._connect()) as conn:
            self._ensure_schema(conn)
            yield conn

    # ---- writing ------------------------------------------------------------------------------

    def add(self, annotation: Annotation) -> int:
        """Append an annotation (validated first); returns its row id.

        Raises:
            AnnotationError: a field is invalid (the message names it and the allowed values).
        """
        a = validate(annotation)
        self.root.mkdir(parents=True, exist_ok=True)
        values = (a.session_id, a.author, a.created or _now(), a.outcome, a.failure_mode, a.rollout, a.frame,
                  a.note, a.constraint_version, _params_json(a.params))
        with closing(self._connect()) as conn:
            self._ensure_schema(conn)
            cur = conn.execute(
                "INSERT INTO annotations (session_id, author, created, outcome, failure_mode, rollout, frame, note, "
                "constraint_version, params_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", values)
            return int(cur.lastrowid)

    # ---- reading ------------------------------------------------------------------------------

    def _select(self, where: str = "", args: Sequence[Any] = ()) -> list[Annotation]:
        with self._reader() as conn:
            if conn is None:
                return []
            rows = conn.execute(f"SELECT {', '.join(_COLUMNS)} FROM annotations {where} ORDER BY id", args).fetchall()
        return [_row(r) for r in rows]

    _CURRENT = "WHERE id IN (SELECT MAX(id) FROM annotations GROUP BY session_id, author)"

    def history(self, session_id: str) -> list[Annotation]:
        """Every annotation of a session, oldest first (all authors, superseded rows included)."""
        return self._select("WHERE session_id = ?", (session_id,))

    def current(self, session_id: str) -> dict[str, Annotation]:
        """The current label of each author of a session (their newest row), by author."""
        rows = self._select("WHERE id IN (SELECT MAX(id) FROM annotations WHERE session_id = ? GROUP BY author)",
                            (session_id,))
        return {a.author: a for a in rows}

    def all_current(self) -> list[Annotation]:
        """The current label of every (session, author) pair in the store, oldest first."""
        return self._select(self._CURRENT)

    def annotated_sessions(self, author: str | None = None) -> set[str]:
        """The ids of the sessions with at least one label (by ``author`` if given)."""
        with self._reader() as conn:
            if conn is None:
                return set()
            if author is None:
                rows = conn.execute("SELECT DISTINCT session_id FROM annotations").fetchall()
            else:
                rows = conn.execute("SELECT DISTINCT session_id FROM annotations WHERE author = ?",
                                    (author.strip(),)).fetchall()
        return {r[0] for r in rows}

    def suggestions(self, author: str | None = None) -> dict[str, list[str]]:
        """What the annotate panel offers again.

        Returns:
            ``{"notes": [...], "failure_modes": [...]}``: the most recent distinct non-empty notes
            (newest first, at most `MAX_NOTE_SUGGESTIONS`), and all five failure modes, the most
            used first (ties and unused modes in the paper's order). With ``author``, only that
            author's rows count.
        """
        where, args = ("WHERE author = ?", (author.strip(),)) if author else ("", ())
        with self._reader() as conn:
            if conn is None:
                notes, modes = [], []
            else:
                notes = conn.execute(
                    f"SELECT note FROM annotations {where + (' AND' if where else 'WHERE')} note <> '' "
                    "GROUP BY note ORDER BY MAX(id) DESC LIMIT ?", (*args, MAX_NOTE_SUGGESTIONS)).fetchall()
                modes = conn.execute(
                    f"SELECT failure_mode, COUNT(*) FROM annotations {where + (' AND' if where else 'WHERE')} "
                    "failure_mode IS NOT NULL GROUP BY failure_mode", args).fetchall()
        counts = Counter({m: n for m, n in modes})
        ordered = sorted(FAILURE_MODES, key=lambda m: (-counts[m], FAILURE_MODES.index(m)))
        return {"notes": [n[0] for n in notes], "failure_modes": ordered}

    def next_unannotated(self, session_ids: Sequence[str], after: str | None = None,
                         author: str | None = None) -> str | None:
        """The next session without a label, in the order given (the store's listing order).

        Args:
            session_ids: the sessions in store order.
            after: start after this session (the one on screen) and wrap around past the end;
                None (or an id not in the list) starts at the first.
            author: count only this author's labels (None: a label by anyone counts).

        Returns:
            A session id, or None when every session (other than ``after``) is labelled.
        """
        done = self.annotated_sessions(author)
        ids = list(session_ids)
        start = ids.index(after) + 1 if after in ids else 0
        for sid in ids[start:] + ids[:start]:
            if sid != after and sid not in done:
                return sid
        return None

    @staticmethod
    def is_outdated(annotation: Annotation, current_constraint_version: int | None, current_params: Any) -> bool:
        """Whether a label was made against another constraint version or other parameters.

        A label with no recorded parameters (``params == {}``) is judged on the constraint version
        alone. ``current_params`` is a PipelineConfig or its dict.
        """
        if annotation.constraint_version != current_constraint_version:
            return True
        if not annotation.params or current_params is None:
            return False
        return _params_json(annotation.params) != _params_json(current_params)


def annotation_context(session: Any) -> tuple[int | None, dict[str, Any]]:
    """What a new label of ``session`` is made against: (newest done constraints version, config dict)."""
    rec = session.latest_record("constraints", "done")
    return (rec.version if rec is not None else None), dict(session.manifest.get("config") or {})


def _split_sql(script: str) -> list[str]:
    """Split a migration into statements; a trigger body's inner ';' stays with its statement."""
    out, buf = [], ""
    for line in script.strip().splitlines():
        buf += line + "\n"
        if sqlite3.complete_statement(buf):
            out.append(buf.strip())
            buf = ""
    if buf.strip():
        out.append(buf.strip())
    return out
