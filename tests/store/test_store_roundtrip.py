"""Lossless round trips of every stage dataclass through a real session directory."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

import pipeline.core.types as t
from emboalign_viz.store import SessionStore, validate_session
from emboalign_viz.store.codec import encode, fingerprint, outputs_equal
from pipeline.core.config import PipelineConfig
from pipeline.core.video import decode_mp4, encode_mp4
from tests.store import synthetic as S


@pytest.fixture
def session(tmp_path):
    return SessionStore(tmp_path / "store").create(PipelineConfig(), "stack the blocks", ["benchmark"], task="stack")


def _bundles():
    """The bundle outputs the stage graph stores, built from the synthetic parts."""
    return {
        "Scores": t.Scores(S.plausibility(), tuple(S.diagnostics(i) for i in range(3))),
        "Tracks": t.Tracks((S.track2d(0), S.track2d(2))),
        "Lifted": t.Lifted((S.track3d(0),)),
        "SelectionResult": t.SelectionResult(S.selection(), (S.rollout_cost(0), S.rollout_cost(2))),
        "OptimizeResult": t.OptimizeResult(S.trajectory("optimized"), S.opt_trace()),
        "Execution": t.Execution(S.verdict(), "optimized", {"poses": np.zeros((3, 4, 4)), "events": ["grasp"]}),
    }


def test_synthetic_covers_every_dataclass_of_pipeline_types():
    names = {n for n, o in vars(t).items()
             if isinstance(o, type) and dataclasses.is_dataclass(o) and o.__module__ == t.__name__}
    assert names <= set(S.all_outputs()) | set(_bundles())


@pytest.mark.parametrize("name", sorted(set(S.all_outputs()) | set(_bundles())))
def test_every_dataclass_round_trips_losslessly(session, name):
    obj = {**S.all_outputs(), **_bundles()}[name]
    rec = session.save_output("observation", obj, backend="test")
    back = session.load_output("observation", rec.version)
    assert type(back) is type(obj)
    assert outputs_equal(back, obj)
    assert rec.type == name


def test_scalars_containers_and_special_floats_round_trip(session):
    value = {
        1: "int key", "s": (1, 2.5, None, True, "x"), "list": [np.float32(1.5), np.int64(3), np.bool_(False)],
        "__dunder": b"\x00\x01raw", "nan": math.nan, "inf": math.inf, "ninf": -math.inf,
        "arrays": [np.arange(6, dtype=np.uint16).reshape(2, 3), np.array([np.nan, 1.0], np.float32),
                   np.array(["ab", "c"]), np.zeros((0, 3)), np.array([1 + 2j])],
        "big": 2**70,
    }
    rec = session.save_output("execute", t.Execution(S.verdict(), "x", value))
    back = session.load_output("execute", rec.version).record
    assert outputs_equal(back, value)
    assert type(back["list"][0]) is np.float32 and list(back) == list(value)
    assert outputs_equal(back["arrays"], value["arrays"])


def test_outputs_equal_is_strict():
    a = S.track2d(0)
    assert outputs_equal(a, S.track2d(0))
    assert not outputs_equal(a, dataclasses.replace(a, uv=a.uv + 1e-12))
    assert not outputs_equal(a, dataclasses.replace(a, uv=a.uv.astype(np.float32)))
    assert not outputs_equal((1, 2), [1, 2])
    assert outputs_equal(math.nan, math.nan)


def test_observation_side_files(session):
    obs = S.observation()
    rec = session.save_output("observation", obs, backend="embedded:sim-tabletop")
    folder = session.path / "observation" / f"v{rec.version}"
    assert {"rgb.png", "depth.npy", "camera.json", "output.json", "arrays.npz"} <= {p.name for p in folder.iterdir()}
    depth = np.load(folder / "depth.npy")
    assert depth.dtype == np.float32 and np.array_equal(depth, obs.depth)
    cam = json.loads((folder / "camera.json").read_text())
    assert np.array_equal(np.array(cam["K"]), obs.camera.K)
    assert np.array_equal(np.array(cam["T_world_cam"]), obs.camera.T_world_cam)
    assert (cam["width"], cam["height"]) == (obs.camera.width, obs.camera.height)


def test_rollouts_stored_as_mp4_not_raw_frames(session):
    rs = S.rollout_set(3)
    rec = session.save_output("rollouts", rs)
    folder = session.path / "rollouts" / "v1"
    for r in rs.rollouts:
        assert (folder / f"rollout_{r.index:02d}.mp4").read_bytes() == r.video_mp4
    assert not (folder / "arrays.npz").exists()  # no raw frames anywhere
    assert outputs_equal(session.load_output("rollouts"), rs)
    assert rec.summary == {"count": 3}


def test_frames_that_do_not_match_their_mp4_are_stored_raw(session):
    r = S.rollout(0)
    odd = dataclasses.replace(r, frames=r.frames.copy())
    odd.frames[0, 0, 0, 0] ^= 1
    session.save_output("rollouts", t.RolloutSet((odd,), "x", 0))
    assert (session.path / "rollouts" / "v1" / "arrays.npz").exists()
    assert outputs_equal(session.load_output("rollouts").rollouts[0], odd)


def test_mp4_encode_decode_is_deterministic():
    frames = S.textured_frames(5, 32, 48)
    data = encode_mp4(frames, 10.0)
    a, b = decode_mp4(data), decode_mp4(data)
    assert a.shape == (5, 32, 48, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert encode_mp4(frames, 10.0) == data
    assert np.abs(a.astype(int) - frames).mean() < 12  # lossy but close: RGB order kept
    with pytest.raises(ValueError):
        encode_mp4(frames[..., 0], 10.0)
    with pytest.raises(ValueError):
        decode_mp4(b"not a video")


def test_versions_append_and_earlier_ones_stay(session):
    r1 = session.save_output("constraints", S.program(1), backend="embedded:recorded-program")
    r2 = session.save_output("constraints", S.program(2), backend="user", origin="edit")
    session.save_output("constraints", None, state="failed", error="SyntaxError: line 3")
    assert [r.version for r in session.records("constraints")] == [1, 2, 3]
    assert session.latest_record("constraints").state == "failed"
    assert session.latest_record("constraints", "done").version == 2
    assert session.load_output("constraints").version == 2
    assert session.load_output("constraints", 1).version == 1
    assert (session.path / "constraints/v1/program.py").read_text() == S.PROGRAM
    assert r1.files != r2.files and all((session.path / f).is_file() for f in r1.files + r2.files)
    reopened = SessionStore(session.path.parent).open(session.session_id)
    assert [r.origin for r in reopened.records("constraints")] == ["run", "edit", "run"]


def test_manifest_fields_and_summary(session):
    m = session.manifest
    assert (m["schema"], m["schema_version"], m["task"], m["tags"]) == ("emboalign-viz/session", 1, "stack", ["benchmark"])
    assert m["config"]["n_rollouts"] == 16 and session.config == PipelineConfig()
    assert set(m["stages"]) == set(t.STAGES)
    session.save_output("selection", t.SelectionResult(S.selection(), ()), params={"eps": 2e-3, "T": (1, 2)},
                        duration_s=0.5, inputs=fingerprint(S.plausibility()))
    session.add_verdict(S.verdict(False, "human"), author="ana")
    rows = SessionStore(session.path.parent).list()
    assert [(r.session_id, r.accepted, r.success, r.tags) for r in rows] == [(session.session_id, 2, False, ("benchmark",))]
    assert json.dumps(rows[0].to_dict())
    assert session.verdicts()[0].source == "human"
    assert session.latest_record("selection").params == {"eps": 2e-3, "T": [1, 2]}
    assert validate_session(session.path) == []


def test_eval_only_and_text_helpers(session):
    private = {"defects": {3: "teleport", 5: "deformation"}, "poses": np.random.default_rng(0).random((4, 6, 4, 4))}
    session.save_eval_only("sim_private", private)
    assert outputs_equal(session.load_eval_only("sim_private"), private)
    assert "never reads" in (session.path / "eval_only" / "README.md").read_text()
    session.save_text("notes/why.md", "rollout 3 teleports")
    session.save_json("notes/meta.json", {"a": 1})
    assert session.load_text("notes/why.md") == "rollout 3 teleports" and session.load_json("notes/meta.json") == {"a": 1}
    with pytest.raises(ValueError):
        session.save_text("../escape.txt", "x")
    assert validate_session(session.path) == []


def test_fingerprint_tracks_content():
    assert fingerprint(S.track2d(0)) == fingerprint(S.track2d(0))
    assert fingerprint(S.track2d(0)) != fingerprint(S.track2d(1))
    tree, arrays, files = encode(S.keypoints())
    assert tree["__type__"] == "Keypoints" and "annotated.png" in files and arrays
