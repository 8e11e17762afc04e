"""Corruption that the schema alone does not see (issue 13, item 7): arrays of the wrong shape and a
recording that is not one. `session validate` names them, loading refuses them, `session list` and
`report` mark them and count them nowhere."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from emboalign_viz.report import build_report
from emboalign_viz.store import SessionError, SessionStore, validate_session
from emboalign_viz.store.sessions import DRAFT_PREFIX
from pipeline.core.config import PipelineConfig
from tests.store import synthetic as S


@pytest.fixture
def store(tmp_path):
    return SessionStore(tmp_path / "store")


def _session(store, task="stack"):
    s = store.create(PipelineConfig(task=task), task, task=task)
    s.save_output("observation", S.observation(), backend="embedded:sim-tabletop")
    s.save_output("keypoints", S.keypoints(), backend="embedded:sim-masks")
    return s


def _small_depth(session):
    """Replace the stored depth.npy by one of half the RGB's size (the fault probe's 120x160 vs 240x320)."""
    np.save(session.path / "observation" / "v1" / "depth.npy", np.zeros((S.H // 2, S.W // 2), np.float32))


def _real_recording(session):
    import rerun as rr  # heavy: rerun-sdk writes the real .rrd the check reads back

    rec = rr.RecordingStream("emboalign-test", recording_id=session.session_id)
    rec.set_sinks(rr.FileSink(str(session.recording_path)))
    rec.log("/notes", rr.TextDocument("hello"), static=True)
    rec.flush()
    rec.disconnect()
    session.set_recording()


def test_a_depth_map_of_the_wrong_shape_is_invalid_and_refused_on_load(store):
    s = _session(store)
    _small_depth(s)
    problems = validate_session(s.path)
    assert [(p.file, p.field) for p in problems] == [("observation/v1/depth.npy", "value.depth")]
    assert f"expected dtype <f4 shape [{S.H}, {S.W}]" in problems[0].message
    with pytest.raises(SessionError) as e:
        store.open(s.session_id).load_output("observation")
    assert e.value.file.endswith("observation/v1/depth.npy") and e.value.field == "value.depth"


def test_an_older_session_without_the_recorded_shape_is_checked_against_the_rgb(store):
    """Sessions written before the depth node recorded its shape: the RGB image gives the expected size."""
    s = _session(store)
    out = s.path / "observation" / "v1" / "output.json"
    doc = json.loads(out.read_text())
    node = doc["value"]["fields"]["depth"]
    node.pop("shape"), node.pop("dtype")
    out.write_text(json.dumps(doc))
    assert validate_session(s.path) == []  # untouched, it is still valid
    _small_depth(s)
    problems = validate_session(s.path)
    assert [(p.file, p.field) for p in problems] == [("observation/v1/depth.npy", "value.depth")]
    assert f"expected ({S.H}, {S.W}), the size of the RGB image" in problems[0].message
    with pytest.raises(SessionError, match="the size of the RGB image"):
        s.load_output("observation")


def test_masks_and_camera_must_match_the_rgb_too(store):
    s = store.create(PipelineConfig(), "x", task="stack")
    obs = S.observation()
    bad = replace(obs, instance_masks=obs.instance_masks[:-2])
    s.save_output("observation", bad, backend="embedded:sim-tabletop")
    problems = validate_session(s.path)
    assert any(p.field == "value.instance_masks" and "the size of the RGB image" in p.message for p in problems)


def test_random_bytes_in_the_recording_are_invalid(store):
    s = _session(store)
    _real_recording(s)
    assert validate_session(s.path) == []  # a real recording passes
    s.recording_path.write_bytes(np.random.default_rng(0).bytes(4096))
    problems = validate_session(s.path)
    assert [(p.file, p.field) for p in problems] == [("recording.rrd", "(header)")]
    assert "not a readable Rerun recording" in problems[0].message and "RRF2" in problems[0].message
    s.recording_path.write_bytes(b"")
    assert [p.field for p in validate_session(s.path)] == ["(header)"]


def test_list_and_report_mark_invalid_sessions_and_do_not_count_them(store):
    good, bad_depth, bad_rec = _session(store), _session(store, "pour"), _session(store, "press")
    for s in (good, bad_depth, bad_rec):
        s.add_verdict(S.verdict(True))
    _small_depth(bad_depth)
    bad_rec.recording_path.write_bytes(b"not a recording at all" * 20)
    bad_rec.set_recording()
    assert [r.session_id for r in store.list()] == [good.session_id]
    rows = {r.session_id: r for r in store.list(include_corrupt=True)}
    assert rows[good.session_id].error is None
    assert rows[bad_depth.session_id].error.startswith("invalid: observation/v1/depth.npy: value.depth")
    assert "recording.rrd" in rows[bad_rec.session_id].error
    assert rows[bad_rec.session_id].task == "press"  # the row keeps what the manifest says
    report = build_report(store.root)
    assert [t.session_id for t in report.trials] == [good.session_id]
    for s in (bad_depth, bad_rec):
        assert any(str(s.path) in p and "not counted as a trial" in p for p in report.problems)


def test_a_store_root_that_is_a_file_is_an_error(tmp_path):
    f = tmp_path / "sessions.txt"
    f.write_text("not a directory")
    with pytest.raises(SessionError, match="expected a directory of sessions, found a file"):
        SessionStore(f).list()
    with pytest.raises(SessionError, match="found a file"):
        build_report(f)


def test_a_draft_is_hidden_until_its_first_stage_record(store):
    d = store.create(PipelineConfig(), "x", task="stack", draft=True)
    assert d.is_draft and d.path.name.startswith(DRAFT_PREFIX) and store.list(include_corrupt=True) == []
    d.save_eval_only("world", {"a": 1})
    assert store.list(include_corrupt=True) == []
    d.save_output("observation", S.observation(), backend="embedded:sim-tabletop")
    assert not d.is_draft and d.path.name == d.session_id
    assert [r.session_id for r in store.list()] == [d.session_id]
    assert store.open(d.session_id).load_eval_only("world") == {"a": 1}
    assert validate_session(d.path) == []
    gone = store.create(PipelineConfig(), "y", draft=True)
    assert gone.discard_draft() and not gone.path.exists() and not d.discard_draft()
    assert [p.name for p in store.root.iterdir() if p.is_dir()] == [d.session_id]
