"""Bookmarks: a moment of a trial (session, rollout, frame) marked with a note, in the annotation file.

A bookmark lives in the ``bookmarks`` table of ``<store>/annotations.sqlite`` (schema version 2, added
by a migration of `emboalign_viz.store.annotations`). Like labels, bookmarks are append-only
(triggers refuse UPDATE and DELETE) and carry their author, their time and the constraint version
they were made against. `BookmarksMixin` gives `AnnotationStore` its bookmark methods; this module
imports nothing of ``annotations.py`` (which imports it), so there is no import circle.

The format is written down in ``docs/annotations.md``.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Sequence
from contextlib import AbstractContextManager, closing
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from emboalign_viz.store.fields import FieldError, check_moment, check_owner

MAX_BOOKMARK_NOTE = 2000  # characters, after trimming

# Schema version 1 -> 2: the bookmarks table (run by AnnotationStore's migrations, in one transaction).
BOOKMARKS_MIGRATION = f"""
    CREATE TABLE bookmarks (
        id                 INTEGER PRIMARY KEY AUTOINCREMENT,
        session_id         TEXT    NOT NULL CHECK (session_id <> ''),
        author             TEXT    NOT NULL CHECK (author <> ''),
        created            TEXT    NOT NULL,
        rollout            INTEGER CHECK (rollout IS NULL OR (typeof(rollout) = 'integer' AND rollout >= 0)),
        frame              INTEGER CHECK (frame IS NULL OR (typeof(frame) = 'integer' AND frame >= 0)),
        note               TEXT    NOT NULL DEFAULT '' CHECK (length(note) <= {MAX_BOOKMARK_NOTE}),
        constraint_version INTEGER CHECK (constraint_version IS NULL OR constraint_version >= 1)
    );
    CREATE INDEX bookmarks_by_session ON bookmarks (session_id, id);
    CREATE TRIGGER bookmarks_no_update BEFORE UPDATE ON bookmarks
        BEGIN SELECT RAISE(ABORT, 'bookmarks are append-only: add a new row instead'); END;
    CREATE TRIGGER bookmarks_no_delete BEFORE DELETE ON bookmarks
        BEGIN SELECT RAISE(ABORT, 'bookmarks are append-only: nothing is deleted'); END;
    """

_COLUMNS = ("id", "session_id", "author", "created", "rollout", "frame", "note", "constraint_version")


class BookmarkError(FieldError):
    """A bad bookmark field (``field`` names it; the message says what was expected)."""


@dataclass(frozen=True)
class Bookmark:
    """One marked moment of a trial by one author.

    ``id`` and ``created`` are set by `BookmarksMixin.add_bookmark`; leave them None when making one.
    """

    session_id: str
    author: str
    rollout: int | None = None  # index into the session's rollouts; None: no rollout (none existed)
    frame: int | None = None  # 0-based frame of the time slider; None: no frame
    note: str = ""
    constraint_version: int | None = None  # the constraints stage version it was made against
    id: int | None = None
    created: str | None = None  # ISO 8601, UTC

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON."""
        return asdict(self)


def validate_bookmark(b: Bookmark) -> Bookmark:
    """Check every field; returns the bookmark with its session id, author and note trimmed.

    Raises:
        BookmarkError: naming the field and what was expected.
    """
    check_owner(BookmarkError, b.session_id, b.author, "a bookmark")
    check_moment(BookmarkError, b.rollout, b.frame, b.constraint_version)
    if not isinstance(b.note, str):
        raise BookmarkError("note", f"expected text, got {type(b.note).__name__}")
    note = b.note.strip()
    if len(note) > MAX_BOOKMARK_NOTE:
        raise BookmarkError("note", f"expected at most {MAX_BOOKMARK_NOTE} characters, got {len(note)}")
    if b.created is not None:
        try:
            datetime.fromisoformat(b.created)
        except (TypeError, ValueError):
            raise BookmarkError("created", f"expected an ISO 8601 date-time or None, got {b.created!r}") from None
    return Bookmark(**{**b.__dict__, "session_id": b.session_id.strip(), "author": b.author.strip(), "note": note})


class BookmarksMixin:
    """The bookmark methods of `AnnotationStore` (which provides the connections and the schema)."""

    root: Path

    def _connect(self) -> sqlite3.Connection:  # provided by AnnotationStore
        raise NotImplementedError

    def _ensure_schema(self, conn: sqlite3.Connection) -> None:  # provided by AnnotationStore
        raise NotImplementedError

    def _reader(self) -> AbstractContextManager[sqlite3.Connection | None]:  # provided by AnnotationStore
        raise NotImplementedError

    def add_bookmark(self, bookmark: Bookmark) -> int:
        """Append a bookmark (validated first); returns its row id.

        Raises:
            BookmarkError: a field is invalid (the message names it and what was expected).
        """
        b = validate_bookmark(bookmark)
        self.root.mkdir(parents=True, exist_ok=True)
        created = b.created or datetime.now(timezone.utc).isoformat(timespec="milliseconds")
        with closing(self._connect()) as conn:
            self._ensure_schema(conn)
            cur = conn.execute(
                "INSERT INTO bookmarks (session_id, author, created, rollout, frame, note, constraint_version) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (b.session_id, b.author, created, b.rollout, b.frame, b.note, b.constraint_version))
            return int(cur.lastrowid)

    def bookmarks(self, session_id: str) -> list[Bookmark]:
        """Every bookmark of a session (all authors), oldest first."""
        with self._reader() as conn:
            if conn is None:
                return []
            rows = conn.execute(f"SELECT {', '.join(_COLUMNS)} FROM bookmarks WHERE session_id = ? ORDER BY id",
                                (session_id,)).fetchall()
        return [Bookmark(**dict(zip(_COLUMNS, r))) for r in rows]

    def bookmark_counts(self, authors: Sequence[str] | None = None) -> dict[str, int]:
        """How many bookmarks each session has (only ``authors``' when given); sessions without any are absent."""
        with self._reader() as conn:
            if conn is None:
                return {}
            if authors is None:
                rows = conn.execute("SELECT session_id, COUNT(*) FROM bookmarks GROUP BY session_id").fetchall()
            else:
                names = sorted({a.strip() for a in authors})
                rows = conn.execute(
                    f"SELECT session_id, COUNT(*) FROM bookmarks WHERE author IN ({', '.join('?' * len(names))}) "
                    "GROUP BY session_id", names).fetchall()
        return {sid: int(n) for sid, n in rows}
