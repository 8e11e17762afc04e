"""Bookmarks in the append-only SQLite annotation file, and the migration of a version-1 file."""

from __future__ import annotations

import sqlite3

import pytest

from emboalign_viz.store.annotations import (
    _MIGRATIONS,
    DB_NAME,
    SCHEMA_VERSION,
    Annotation,
    AnnotationStore,
    _split_sql,
)
from emboalign_viz.store.bookmarks import MAX_BOOKMARK_NOTE, Bookmark, BookmarkError


@pytest.fixture
def ann(tmp_path):
    return AnnotationStore(tmp_path)


def test_bookmarks_are_listed_per_session_oldest_first(tmp_path, ann):
    assert ann.bookmarks("s1") == [] and ann.bookmark_counts() == {}
    assert not (tmp_path / DB_NAME).exists()  # reading creates nothing
    i1 = ann.add_bookmark(Bookmark("s1", " alice ", rollout=2, frame=13, note=" lid sinks ", constraint_version=3))
    i2 = ann.add_bookmark(Bookmark("s2", "bob", rollout=0, frame=0))
    i3 = ann.add_bookmark(Bookmark("s1", "bob", rollout=None, frame=4))
    i4 = ann.add_bookmark(Bookmark("s1", "alice", rollout=1, frame=None, note="again"))
    assert i1 < i2 < i3 < i4
    rows = ann.bookmarks("s1")
    assert [b.id for b in rows] == [i1, i3, i4]
    first = rows[0]
    assert (first.session_id, first.author, first.rollout, first.frame, first.note, first.constraint_version) == (
        "s1", "alice", 2, 13, "lid sinks", 3)
    assert first.created.endswith("+00:00")
    assert (rows[1].rollout, rows[1].frame, rows[2].rollout, rows[2].frame) == (None, 4, 1, None)
    assert [b.id for b in ann.bookmarks("s2")] == [i2]
    assert ann.bookmark_counts() == {"s1": 3, "s2": 1}
    assert ann.bookmark_counts(authors=["bob"]) == {"s1": 1, "s2": 1}
    assert ann.bookmark_counts(authors=[" alice"]) == {"s1": 2}
    assert ann.bookmark_counts(authors=[]) == {}
    # Bookmarks are no labels: the label tables stay empty.
    assert ann.all_current() == [] and ann.history("s1") == []
    # Another store object (another browser or process) on the same file sees them at once.
    assert [b.id for b in AnnotationStore(tmp_path).bookmarks("s1")] == [i1, i3, i4]


def test_bookmarks_are_append_only_on_disk(tmp_path, ann):
    ann.add_bookmark(Bookmark("s1", "alice", 0, 1, "x"))
    with sqlite3.connect(tmp_path / DB_NAME) as conn:
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("UPDATE bookmarks SET note = 'changed'")
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("DELETE FROM bookmarks")
        # The CHECK constraints hold for a hand-written row too.
        with pytest.raises(sqlite3.IntegrityError):
            conn.execute("INSERT INTO bookmarks (session_id, author, created, frame) VALUES ('s1', 'a', 't', -1)")
        with pytest.raises(sqlite3.IntegrityError):
            conn.execute("INSERT INTO bookmarks (session_id, author, created, note) VALUES ('s1', 'a', 't', ?)",
                         ("n" * (MAX_BOOKMARK_NOTE + 1),))
    assert [b.note for b in ann.bookmarks("s1")] == ["x"]


@pytest.mark.parametrize("kwargs, field, words", [
    ({"author": ""}, "author", ["author", "non-empty"]),
    ({"author": "  "}, "author", ["author"]),
    ({"session_id": " "}, "session_id", ["session id"]),
    ({"frame": -1}, "frame", [">= 0", "-1"]),
    ({"rollout": -3}, "rollout", [">= 0", "-3"]),
    ({"frame": 2.5}, "frame", ["integer"]),
    ({"rollout": True}, "rollout", ["integer"]),
    ({"constraint_version": 0}, "constraint_version", [">= 1"]),
    ({"note": "x" * (MAX_BOOKMARK_NOTE + 1)}, "note", [f"at most {MAX_BOOKMARK_NOTE}", str(MAX_BOOKMARK_NOTE + 1)]),
    ({"note": None}, "note", ["text"]),
    ({"created": "last tuesday"}, "created", ["ISO 8601"]),
])
def test_bad_bookmark_is_refused_naming_the_field(tmp_path, ann, kwargs, field, words):
    with pytest.raises(BookmarkError) as e:
        ann.add_bookmark(Bookmark(**{"session_id": "s1", "author": "alice", "rollout": 0, "frame": 0, **kwargs}))
    assert e.value.field == field and str(e.value).startswith(f"{field}: ")
    for w in words:
        assert w in str(e.value)
    assert isinstance(e.value, ValueError)
    assert not (tmp_path / DB_NAME).exists()  # nothing was written


def test_a_note_of_exactly_the_limit_is_kept(ann):
    ann.add_bookmark(Bookmark("s1", "alice", note="n" * MAX_BOOKMARK_NOTE + "   "))
    assert len(ann.bookmarks("s1")[0].note) == MAX_BOOKMARK_NOTE


def _v1_file(path) -> None:
    """A file as emboalign-viz wrote it before bookmarks: schema version 1, with two labels."""
    with sqlite3.connect(path) as conn:
        for statement in _split_sql(_MIGRATIONS[0]):
            conn.execute(statement)
        conn.execute("PRAGMA user_version = 1")
        conn.execute("INSERT INTO annotations (session_id, author, created, outcome, failure_mode, rollout, frame, "
                     "note, constraint_version, params_json) VALUES ('s1', 'alice', '2025-05-01T12:00:00.000+00:00', "
                     "'failure', 'depth-estimation', 3, 12, 'bowl floats', 2, '{\"eps\":0.01}')")
        conn.execute("INSERT INTO annotations (session_id, author, created, outcome) "
                     "VALUES ('s2', 'bob', '2025-05-01T12:01:00.000+00:00', 'success')")
    conn.close()


def test_a_version_1_file_is_migrated_in_place_and_keeps_its_rows(tmp_path):
    assert SCHEMA_VERSION == 2 and len(_MIGRATIONS) == 2
    _v1_file(tmp_path / DB_NAME)
    ann = AnnotationStore(tmp_path)
    rows = ann.history("s1")  # the first read migrates
    assert len(rows) == 1
    a = rows[0]
    assert (a.id, a.author, a.created, a.outcome, a.failure_mode, a.rollout, a.frame, a.note, a.constraint_version,
            dict(a.params)) == (1, "alice", "2025-05-01T12:00:00.000+00:00", "failure", "depth-estimation", 3, 12,
                                "bowl floats", 2, {"eps": 0.01})
    assert ann.current("s2")["bob"].outcome == "success"
    with sqlite3.connect(tmp_path / DB_NAME) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
        assert conn.execute("SELECT COUNT(*) FROM annotations").fetchone()[0] == 2
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type IN ('table', 'trigger')")}
    conn.close()
    assert {"annotations", "bookmarks", "annotations_no_update", "annotations_no_delete", "bookmarks_no_update",
            "bookmarks_no_delete"} <= tables
    # The old rows still refuse changes; the new table takes bookmarks; new labels follow the old ones.
    bid = ann.add_bookmark(Bookmark("s1", "alice", 3, 12, "see the bowl"))
    assert ann.add(Annotation("s1", "carol", "success")) == 3
    assert [b.id for b in ann.bookmarks("s1")] == [bid]
    with sqlite3.connect(tmp_path / DB_NAME) as conn:
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("DELETE FROM annotations")
    conn.close()
    # A second store object on the migrated file migrates nothing more.
    again = AnnotationStore(tmp_path)
    assert [r.id for r in again.history("s1")] == [1, 3] and len(again.bookmarks("s1")) == 1


def test_a_failed_migration_leaves_the_version_1_file_as_it_was(tmp_path, monkeypatch):
    from emboalign_viz.store import annotations

    _v1_file(tmp_path / DB_NAME)
    broken = (_MIGRATIONS[0], _MIGRATIONS[1] + "\nCREATE TABLE annotations (x INTEGER);")  # fails after the bookmarks
    monkeypatch.setattr(annotations, "_MIGRATIONS", broken)
    with pytest.raises(sqlite3.OperationalError, match="already exists"):
        AnnotationStore(tmp_path).history("s1")
    with sqlite3.connect(tmp_path / DB_NAME) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert conn.execute("SELECT COUNT(*) FROM annotations").fetchone()[0] == 2
    conn.close()
    assert "bookmarks" not in tables  # rolled back as one transaction
