"""Atomic writes, corrupt sessions, validation and the store root."""

from __future__ import annotations

import io
import json
import re
import zipfile

import numpy as np
import pytest

import emboalign_viz.store.values as values_mod
from emboalign_viz.store import SessionError, SessionStore, validate_main, validate_session
from emboalign_viz.store.atomic import atomic_write, atomic_write_json
from pipeline.core.config import PipelineConfig
from tests.store import synthetic as S


@pytest.fixture
def store(tmp_path):
    return SessionStore(tmp_path / "store")


@pytest.fixture
def session(store):
    s = store.create(PipelineConfig(), "stack", task="stack")
    s.save_output("observation", S.observation(), backend="embedded:sim-tabletop")
    s.save_output("keypoints", S.keypoints(), backend="embedded:sim-masks")
    return s


def _leftovers(folder):
    return [p for p in folder.rglob("*") if ".tmp-" in p.name]


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    path = tmp_path / "manifest.json"
    atomic_write_json(path, {"ok": 1})

    def half_then_crash(f):
        f.write(b'{"truncated": ')
        raise RuntimeError("disk pulled")

    with pytest.raises(RuntimeError):
        atomic_write(path, half_then_crash)
    assert json.loads(path.read_text()) == {"ok": 1}
    assert _leftovers(tmp_path) == []


def test_a_failing_serializer_leaves_the_session_as_it_was(session, monkeypatch):
    before = (session.path / "manifest.json").read_bytes()

    class Opaque:
        pass

    with pytest.raises(TypeError, match="Opaque"):
        session.save_output("execute", {"bad": Opaque()})

    def crash(arrays):
        raise OSError("no space left")

    monkeypatch.setattr(values_mod, "npz_bytes", crash)
    with pytest.raises(OSError):
        session.save_output("keypoints", S.keypoints())
    assert (session.path / "manifest.json").read_bytes() == before
    assert not (session.path / "keypoints" / "v2").exists()
    assert _leftovers(session.path) == []
    monkeypatch.undo()
    assert session.save_output("keypoints", S.keypoints()).version == 2


def test_corrupt_manifest_names_the_file(store, session):
    (session.path / "manifest.json").write_text('{"schema": "emboalign-viz/session", ')
    with pytest.raises(SessionError) as e:
        store.open(session.session_id)
    assert e.value.file.endswith("manifest.json") and "not valid JSON" in e.value.message


def test_wrong_field_type_names_the_field(store, session):
    m = json.loads((session.path / "manifest.json").read_text())
    m["stages"]["keypoints"][0]["duration_s"] = "fast"
    (session.path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(SessionError) as e:
        store.open(session.path)
    assert e.value.field == "stages.keypoints[0].duration_s"
    assert "expected number, got string" in str(e.value)


def test_future_schema_version_is_refused_with_a_fix(store, session):
    m = json.loads((session.path / "manifest.json").read_text())
    m["schema_version"] = 2
    (session.path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(SessionError) as e:
        store.open(session.path)
    assert e.value.field == "schema_version" and "newer" in e.value.message and "upgrade" in e.value.message


def test_missing_npz_and_missing_array(session):
    npz = session.path / "keypoints" / "v1" / "arrays.npz"
    data = np.load(npz)
    kept = {k: data[k] for k in data.files if k != "value.xyz"}
    data.close()
    buf = io.BytesIO()
    np.savez_compressed(buf, **kept)
    npz.write_bytes(buf.getvalue())
    with pytest.raises(SessionError) as e:
        session.load_output("keypoints")
    assert e.value.file.endswith("keypoints/v1/arrays.npz") and e.value.field == "value.xyz"
    assert "missing" in e.value.message
    npz.unlink()
    with pytest.raises(SessionError) as e:
        session.load_output("keypoints")
    assert e.value.file.endswith("keypoints/v1/arrays.npz") and "missing" in e.value.message


def test_wrong_type_in_an_output_names_file_and_field(session):
    out = session.path / "keypoints" / "v1" / "output.json"
    doc = json.loads(out.read_text())
    doc["value"]["fields"]["uv"] = "not an array"
    out.write_text(json.dumps(doc))
    with pytest.raises(SessionError) as e:
        session.load_output("keypoints")
    assert e.value.file.endswith("keypoints/v1/output.json") and e.value.field == "value.uv"
    assert "expected" in e.value.message and "ndarray" in e.value.message


def test_validate_session_reports_every_problem(session, capsys):
    assert validate_session(session.path) == []
    assert validate_main(session.path) == 0
    (session.path / "observation" / "v1" / "rgb.png").unlink()
    with zipfile.ZipFile(session.path / "keypoints" / "v1" / "arrays.npz", "w") as z:
        z.writestr("garbage.txt", "x")
    m = json.loads((session.path / "manifest.json").read_text())
    m["recording"] = "recording.rrd"
    (session.path / "manifest.json").write_text(json.dumps(m))
    problems = validate_session(session.path)
    files = {p.file for p in problems}
    assert "observation/v1/rgb.png" in files  # listed file missing
    assert "keypoints/v1/arrays.npz" in files  # the array the output references is gone
    assert any(p.field == "recording" for p in problems)
    capsys.readouterr()
    assert validate_main(session.path) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(problems) and all(line.count(": ") >= 2 for line in lines)


def test_validate_session_schema_problems(session):
    m = json.loads((session.path / "manifest.json").read_text())
    del m["instruction"]
    m["stages"]["bogus"] = []
    m["verdicts"] = [{"index": 1, "source": "oracle", "success": True, "reason": "", "recorded": "x", "file": "v.json"}]
    (session.path / "manifest.json").write_text(json.dumps(m))
    got = {(p.file, p.field) for p in validate_session(session.path)}
    assert {("manifest.json", "instruction"), ("manifest.json", "stages.bogus"),
            ("manifest.json", "verdicts[0].source"), ("manifest.json", "verdicts[0].recorded")} <= got


def test_list_skips_a_corrupt_session_and_keeps_the_others(store, session):
    good = store.create(PipelineConfig(task="pour"), "pour", task="pour")
    (session.path / "manifest.json").write_text("{ nope")
    assert [r.session_id for r in store.list()] == [good.session_id]
    flagged = store.list(include_corrupt=True)
    assert len(flagged) == 2 and any(r.error and "manifest.json" in r.error for r in flagged)
    assert store.open(good.session_id).manifest["task"] == "pour"


def test_unwritable_store_root_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("a regular file where a directory should be")
    bad = SessionStore(blocker / "sub")
    with pytest.raises(SessionError) as e:
        bad.create(PipelineConfig(), "x")
    assert str(blocker / "sub") in str(e.value) and "not writable" in str(e.value) and "--store" in str(e.value)
    assert bad.list() == []


def test_session_ids_and_env_default(tmp_path, monkeypatch):
    monkeypatch.setenv("EMBOALIGN_SESSIONS", str(tmp_path / "env-store"))
    s = SessionStore().create(PipelineConfig(task="place-securely", seed=4), "x", task="place-securely")
    assert s.path.parent == tmp_path / "env-store"
    assert re.fullmatch(r"\d{8}-\d{6}-place-securely-s4-[0-9a-f]{4}", s.session_id)
    imported = SessionStore(tmp_path / "b").create(None, "scene from disk")
    assert "-scene-s0-" in imported.session_id and imported.manifest["task"] is None
