"""The append-only SQLite annotation store, on a real file."""

from __future__ import annotations

import sqlite3
import threading
from dataclasses import replace

import pytest

from emboalign_viz.store.annotations import (
    DB_NAME,
    FAILURE_MODES,
    SCHEMA_VERSION,
    Annotation,
    AnnotationError,
    AnnotationStore,
    annotation_context,
)
from emboalign_viz.store.sessions import SessionStore
from pipeline.core.config import PipelineConfig


@pytest.fixture
def ann(tmp_path):
    return AnnotationStore(tmp_path)


def test_reading_an_empty_store_creates_nothing(tmp_path, ann):
    assert ann.current("x") == {} and ann.history("x") == [] and ann.all_current() == []
    assert ann.suggestions() == {"notes": [], "failure_modes": list(FAILURE_MODES)}
    assert ann.next_unannotated(["a", "b"]) == "a"
    assert not (tmp_path / DB_NAME).exists()


def test_latest_row_per_author_is_current_and_history_keeps_everything(tmp_path, ann):
    i1 = ann.add(Annotation("s1", "alice", "failure", "depth-estimation", note="first"))
    i2 = ann.add(Annotation("s1", "bob", "success"))
    i3 = ann.add(Annotation("s1", "alice", "failure", "other", rollout=2, frame=7, note="second"))
    ann.add(Annotation("s2", "alice", "success"))
    assert i1 < i2 < i3
    cur = ann.current("s1")
    assert set(cur) == {"alice", "bob"}
    assert (cur["alice"].id, cur["alice"].failure_mode, cur["alice"].rollout, cur["alice"].frame) == (i3, "other", 2, 7)
    assert cur["bob"].outcome == "success" and cur["bob"].failure_mode is None
    assert [a.id for a in ann.history("s1")] == [i1, i2, i3]
    assert sorted((a.session_id, a.author) for a in ann.all_current()) == [("s1", "alice"), ("s1", "bob"),
                                                                          ("s2", "alice")]
    assert cur["alice"].created.endswith("+00:00")
    # Append-only on disk: the file refuses updates and deletes.
    with sqlite3.connect(tmp_path / DB_NAME) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("UPDATE annotations SET outcome = 'success'")
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("DELETE FROM annotations")


def test_params_round_trip_and_author_is_stripped(ann):
    cfg = PipelineConfig(task="pour").to_dict()
    ann.add(Annotation("s1", "  carol ", "failure", None, note=" n ", constraint_version=3, params=cfg))
    a = ann.current("s1")["carol"]
    assert a.author == "carol" and a.note == "n" and a.constraint_version == 3 and a.failure_mode is None
    assert dict(a.params)["task"] == "pour" and dict(a.params)["optimize"]["workspace_min"] == [-0.2, -0.6, -0.05]


def test_suggestions_recent_notes_and_modes_by_use(ann):
    ann.add(Annotation("s1", "alice", "failure", "depth-estimation", note="depth off"))
    ann.add(Annotation("s2", "alice", "failure", "other", note="grasp slipped"))
    ann.add(Annotation("s3", "bob", "failure", "depth-estimation", note="depth off"))
    ann.add(Annotation("s4", "bob", "failure", "retargeting-failure", note=""))
    ann.add(Annotation("s5", "bob", "failure", "retargeting-failure", note="fit residual high"))
    s = ann.suggestions()
    assert s["notes"] == ["fit residual high", "depth off", "grasp slipped"]
    assert s["failure_modes"] == ["retargeting-failure", "depth-estimation", "other", "video-generation-quality",
                                  "vlm-keypoint-referring"]
    s = ann.suggestions(author="alice")
    assert s["notes"] == ["grasp slipped", "depth off"]
    assert s["failure_modes"][:2] == ["depth-estimation", "other"] and len(s["failure_modes"]) == 5


def test_next_unannotated_follows_store_order_and_wraps(ann):
    order = ["a", "b", "c", "d"]
    ann.add(Annotation("b", "alice", "success"))
    ann.add(Annotation("c", "bob", "success"))
    assert ann.next_unannotated(order) == "a"
    assert ann.next_unannotated(order, after="a") == "d"
    assert ann.next_unannotated(order, after="d") == "a"
    assert ann.next_unannotated(order, after="zzz") == "a"
    assert ann.next_unannotated(order, after="a", author="alice") == "c"
    ann.add(Annotation("a", "bob", "success"))
    ann.add(Annotation("d", "bob", "failure"))
    assert ann.next_unannotated(order) is None
    assert ann.next_unannotated(order, after="b", author="bob") is None  # b is on screen: not offered again


def test_is_outdated_marks_older_constraint_version_or_other_params(tmp_path, ann):
    session = SessionStore(tmp_path / "s").create(PipelineConfig(task="stack"), "stack")
    version, params = annotation_context(session)
    assert version is None and params["task"] == "stack"
    a = Annotation("s", "alice", "success", constraint_version=2, params=params)
    assert not ann.is_outdated(a, 2, params)
    assert not ann.is_outdated(a, 2, PipelineConfig(task="stack"))  # a config object is compared as its dict
    assert ann.is_outdated(a, 3, params)  # the constraints were edited since
    assert ann.is_outdated(a, None, params)
    assert ann.is_outdated(a, 2, replace(PipelineConfig(task="stack"), eps=2 * PipelineConfig().eps))  # eps changed
    assert not ann.is_outdated(replace(a, params={}), 2, params)  # no params recorded: version alone decides


@pytest.mark.parametrize("kwargs, field, words", [
    ({"failure_mode": "gremlins"}, "failure_mode", ["gremlins", "video-generation-quality", "other"]),
    ({"author": ""}, "author", ["author"]),
    ({"author": "   "}, "author", ["author"]),
    ({"outcome": "success", "failure_mode": "other"}, "failure_mode", ["success", "no failure mode"]),
    ({"outcome": "meh"}, "outcome", ["success", "failure", "meh"]),
    ({"rollout": -1}, "rollout", [">= 0"]),
    ({"frame": 1.5}, "frame", ["integer"]),
    ({"rollout": True}, "rollout", ["integer"]),
    ({"constraint_version": 0}, "constraint_version", [">= 1"]),
    ({"session_id": ""}, "session_id", ["session id"]),
    ({"params": {"x": float("nan")}}, "params", ["JSON"]),
    ({"params": [1, 2]}, "params", ["dict"]),
    ({"created": "yesterday"}, "created", ["ISO 8601"]),
])
def test_bad_input_is_refused_naming_the_field(ann, kwargs, field, words):
    base = {"session_id": "s1", "author": "alice", "outcome": "failure"}
    with pytest.raises(AnnotationError) as e:
        ann.add(Annotation(**{**base, **kwargs}))
    assert e.value.field == field and str(e.value).startswith(f"{field}: ")
    for w in words:
        assert w in str(e.value)
    assert ann.all_current() == []


def test_two_threads_add_100_each_and_another_store_sees_all(tmp_path, ann):
    errors = []

    def work(author):
        try:
            for i in range(100):
                ann.add(Annotation(f"s{i % 7}", author, "failure" if i % 2 else "success",
                                   "other" if i % 2 else None, note=f"{author} {i}"))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(a,)) for a in ("alice", "bob")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    other = AnnotationStore(tmp_path)  # another browser / process on the same file
    rows = [a for s in range(7) for a in other.history(f"s{s}")]
    assert len(rows) == 200 and len({a.id for a in rows}) == 200
    assert sorted(a.note for a in rows) == sorted(f"{a} {i}" for a in ("alice", "bob") for i in range(100))
    assert len(other.all_current()) == 14
    assert other.current("s0")["alice"].note == "alice 98"  # i = 98 is alice's last row for s0


def test_a_newer_schema_is_refused_with_upgrade_hint(tmp_path, ann):
    ann.add(Annotation("s1", "alice", "success"))
    with sqlite3.connect(tmp_path / DB_NAME) as conn:
        conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(AnnotationError, match="upgrade"):
        AnnotationStore(tmp_path).current("s1")
