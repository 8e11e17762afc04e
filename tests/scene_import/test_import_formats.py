"""`emboalign-viz import` of stage outputs a pipeline wrote elsewhere: 2D / 3D tracks, scores, a VLM's answer,
rollout depth as .npz; each round-trips through the session and the later stages run on it with no model."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from emboalign_viz.app.restore import STAGES_JSON, stale_in_session, trial_from_session
from emboalign_viz.cli.imports import import_scene
from emboalign_viz.cli.main import main
from emboalign_viz.store import Session, validate_session
from pipeline.constraints.imported import load_answer
from pipeline.core.context import StageContext
from pipeline.depth.files import FileDepth
from pipeline.depth.lifting import project
from pipeline.keypoints.proposal import propose_keypoints
from pipeline.observation.files import SceneImportError
from pipeline.plausibility.imported import load_scores
from pipeline.rollouts.frames import resample_plan
from pipeline.tracking.imported import ImportedTracks2D
from tests.scene_import._scene import (
    truth_tracks,
    write_tracks2d,
    write_tracks3d,
    write_vlm_answer,
)

T = 24  # frames per rollout after resampling (the videos have 37)
NAMES = ["rollout_0", "rollout_1", "rollout_2"]


@pytest.fixture(scope="module")
def files(scene, rollout_files, tmp_path_factory):
    """The stage outputs of the three rollout videos, as a pipeline elsewhere would write them."""
    root = tmp_path_factory.mktemp("outputs")
    kp = propose_keypoints(scene.obs)
    scores = root / "scores.json"
    scores.write_text(json.dumps({"rollout_0": 0.21, "rollout_1": 0.12, "rollout_2": 0.35}))
    return {"kp": kp, "videos": rollout_files[0], "depth": rollout_files[1], "scores": scores,
            "tracks2d": write_tracks2d(scene, kp, root / "tracks2d.npz"),
            "tracks3d": write_tracks3d(scene, kp, root / "tracks3d.npz", t=T),
            "answer": write_vlm_answer(scene, kp, root / "answer.txt"), "root": root}


def _args(scene, files, store, **kw):
    a = dict(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, extrinsics=scene.T_txt,
             instruction=scene.obs.instruction, masks=scene.masks, rollouts=files["videos"], frames=T, store=store)
    a.update(kw)
    return a


def _reopen_and_check_current(session):
    """The reopened trial with every stored stage done and reused (same backends, same fingerprints)."""
    assert stale_in_session(session) == {}
    trial = trial_from_session(session)
    for stage in ("observation", "keypoints", "constraints", "rollouts", "plausibility", "tracking", "depth"):
        assert trial.state(stage) == "done", stage
        assert trial.run_stage(stage).state == "reused", stage
    return trial


def test_videos_tracks2d_depth_scores_answer_round_trip_and_run_to_optimize(scene, files, tmp_path):
    res = import_scene(**_args(scene, files, tmp_path, rollout_depth=files["depth"], tracks2d=files["tracks2d"],
                               scores=files["scores"], vlm_answer=files["answer"]))
    assert res["errors"] == [] and res["notes"] == []
    assert res["imported"] == {"constraints": "import:vlm-answer", "plausibility": "import:scores",
                               "tracking": "import:tracks2d"}
    assert res["backends"]["depth"] == "files:video_depth" and res["stages"]["depth"] == "done"
    session = Session.load(res["session"])
    assert validate_session(session.path) == []
    stages = session.load_json(STAGES_JSON)["stages"]
    assert stages["tracking"]["time"] == ["source-indices"] * 3 and max(stages["tracking"]["frame0_offset_px"]) < 0.01
    assert session.load_text("vlm/v1/raw_answer.txt") == files["answer"].read_text()
    assert session.latest_record("constraints", "done").backend == "import:vlm-answer"
    np.testing.assert_allclose(session.load_output("plausibility").plausibility.s_vis, [0.21, 0.12, 0.35])
    trial = _reopen_and_check_current(session)
    try:
        names = trial.backends.names
        assert (names["plausibility"], names["tracking"], names["vlm"]) == ("import:scores", "import:tracks2d",
                                                                            "import:vlm-answer")
        # The tracks are the file's, at the videos' source indices, mapped from 400x300 onto 320x240.
        xyz, _ = truth_tracks(scene, files["kp"])
        idx = resample_plan(37, (400, 300), T, (320, 240))["indices"]
        tr = trial.outputs["tracking"].tracks[0]
        uv, _ = project(xyz[tr.rollout][idx].reshape(-1, 3), scene.obs.camera)
        assert np.max(np.abs(tr.uv - uv.reshape(T, -1, 2))) < 1e-3
        trial.set_config(fallback="min-cost")
        for rec in trial.run_all(until="optimize"):
            assert rec.state in ("done", "reused"), (rec.stage, rec.error)
        assert trial.state("optimize") == "done"
        assert all(t.backend == "import:tracks2d" for t in trial.outputs["tracking"].tracks)
    finally:
        trial.close()


def test_3d_tracks_win_over_depth_and_selection_grasp_retarget_run(scene, files, tmp_path):
    moved = tmp_path / "elsewhere.npz"
    shutil.copy(files["tracks3d"], moved)
    res = import_scene(**_args(scene, files, tmp_path / "store", rollout_depth=files["depth"], tracks3d=moved,
                               scores=files["scores"], constraints=None, vlm_answer=files["answer"]))
    assert res["errors"] == [] and res["imported"]["depth"] == "import:tracks3d"
    assert res["imported"]["tracking"] == "import:tracks3d" and "3D tracks win" in res["notes"][-1]
    moved.unlink()  # the session keeps its own copy of the arrays
    session = Session.load(res["session"])
    trial = _reopen_and_check_current(session)
    try:
        assert trial.backends.names["depth"] == "import:tracks3d"
        for stage in ("selection", "grasp", "retarget"):
            rec = trial.run_stage(stage)
            assert rec.state == "done", (stage, rec.error)
        i = trial.accepted_rollout()
        assert i in (0, 1), "a clean rollout, not the wrong-object one"
        xyz, valid = np.load(files["tracks3d"])["xyz"], np.load(files["tracks3d"])["valid"]
        lifted = trial.outputs["depth"].get(i)
        np.testing.assert_array_equal(lifted.xyz, xyz[i])
        np.testing.assert_array_equal(lifted.valid, valid[i])
        assert lifted.backend == "import:tracks3d" and lifted.depth_fit.space == "imported"
        assert np.isnan(lifted.depth_fit.residual_rmse), "no depth was fitted: no made-up residual"
        assert np.max(trial.outputs["retarget"].fit_residual) < 1e-6
    finally:
        trial.close()


def test_cotracker_per_rollout_folder_equals_the_single_file(scene, files, tmp_path):
    z = np.load(files["tracks2d"])
    folder = tmp_path / "cotracker"
    folder.mkdir()
    for i, name in enumerate(NAMES):  # CoTracker's (1, T, K, 2) and (1, T, K, 1)
        np.savez(folder / f"{name}.npz", pred_tracks=z["tracks"][i:i + 1], pred_visibility=z["visibility"][i:i + 1, ..., None])
    a = import_scene(**_args(scene, files, tmp_path / "a", tracks2d=files["tracks2d"]))
    b = import_scene(**_args(scene, files, tmp_path / "b", tracks2d=folder))
    ta = np.load(Session.load(a["session"]).path / "import/tracks2d.npz")
    tb = np.load(Session.load(b["session"]).path / "import/tracks2d.npz")
    assert a["stages"]["tracking"] == b["stages"]["tracking"] == "done"
    for k in ("uv", "visible", "query_uv"):
        np.testing.assert_array_equal(ta[k], tb[k])


def test_scores_json_list_mapping_npy_and_csv_agree(tmp_path):
    want = [0.21, 0.12, 0.35]
    (tmp_path / "list.json").write_text(json.dumps(want))
    (tmp_path / "map.json").write_text(json.dumps({"rollout_2.mp4": 0.35, "rollout_0": 0.21, "rollout_1": 0.12}))
    (tmp_path / "svis.json").write_text(json.dumps({"s_vis": want}))
    np.save(tmp_path / "s.npy", np.array(want))
    (tmp_path / "named.csv").write_text("name,s_vis\nrollout_1,0.12\nrollout_0,0.21\nrollout_2,0.35\n")
    (tmp_path / "plain.csv").write_text("0.21\n0.12\n0.35\n")
    for f in ("list.json", "map.json", "svis.json", "s.npy", "named.csv", "plain.csv"):
        np.testing.assert_allclose(load_scores(tmp_path / f, NAMES).s_vis, want, err_msg=f)


@pytest.mark.parametrize("name, content, match", [
    ("short.json", [0.1, 0.2], r"short\.json: scores: 2 scores; expected N = 3"),
    ("nan.json", [0.1, "x", 0.3], r"nan\.json: scores: \[1\]: 'x' is not a number"),
    ("unknown.json", {"rollout_0": 0.1, "rollout_1": 0.2, "other": 0.3}, r"no video named 'other'"),
    ("missing.json", {"rollout_0": 0.1, "rollout_1": 0.2}, r"no score for 'rollout_2'"),
    ("bad.txt", [0.1, 0.2, 0.3], r"bad\.txt: scores: unknown format \.txt"),
])
def test_bad_scores_are_named(tmp_path, name, content, match):
    (tmp_path / name).write_text(json.dumps(content))
    with pytest.raises(SceneImportError, match=match):
        load_scores(tmp_path / name, NAMES)
    np.save(tmp_path / "inf.npy", np.array([0.1, np.inf, 0.3]))
    with pytest.raises(SceneImportError, match=r"inf\.npy: scores: \[1\]: inf; expected a finite number"):
        load_scores(tmp_path / "inf.npy", NAMES)


def test_rollout_depth_npz_stacks_and_per_frame_files(scene, files, tmp_path):
    src = FileDepth(files["depth"])
    stacks, frames = tmp_path / "stacks", tmp_path / "frames"
    stacks.mkdir()
    for i, name in enumerate(NAMES):
        d = np.load(files["depth"] / f"{name}.npy")
        np.savez_compressed(stacks / f"{name}.npz", depth=d)
        (frames / name).mkdir(parents=True)
        for t in range(d.shape[0]):
            np.savez(frames / name / f"{t:04d}.npz", d[t])  # a single array under any key
    res = import_scene(**_args(scene, files, tmp_path / "store", rollout_depth=stacks))
    session = Session.load(res["session"])
    trial = trial_from_session(session)
    try:
        r = session.load_output("rollouts").rollouts[1]
        want = src.estimate(r, StageContext())
        for folder in (stacks, frames):
            assert FileDepth(folder).probe(1)["frames"] == 37
            np.testing.assert_array_equal(FileDepth(folder).estimate(r, StageContext()), want)
        assert trial.backends.names["depth"] == "files:stacks"
    finally:
        trial.close()
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in NAMES:
        np.savez(bad / f"{name}.npz", a=np.ones((3, 4, 4)), b=np.ones((3, 4, 4)))
    store = tmp_path / "bad_store"
    with pytest.raises(SceneImportError, match=r"rollout_0\.npz: depth: no array named 'depth' and 2 arrays \(a, b\)"):
        import_scene(**_args(scene, files, store, rollout_depth=bad))
    assert not store.exists() or not any(store.iterdir())


def test_vlm_answer_fenced_bare_or_chat_json_parses_as_the_vlm_does(scene, files, tmp_path):
    fenced = load_answer(files["answer"])
    source = fenced.write(scene.obs, files["kp"], StageContext()).source
    bare = tmp_path / "bare.py.txt"
    bare.write_text(source)
    chat = tmp_path / "chat.json"
    chat.write_text(json.dumps({"choices": [{"message": {"content": files["answer"].read_text()}}]}))
    for f in (bare, chat):
        ans = load_answer(f).write(scene.obs, files["kp"], StageContext())
        assert ans.source.strip() == source.strip(), f
        assert ans.metadata["parse_errors"] == [] and ans.metadata["raw_answer"] == f.read_text()


@pytest.mark.parametrize("text, match", [
    ("", r"empty"),
    ("I cannot see the image, sorry.", r"no ```python code block, and the whole answer as a program: .*line 1"),
    ("Sure:\n```python\ndef c(end_effector, keypoints):\n    return (\n```\n", r"the program in its code block: "),
    ("```python\nx = 1\n```\n", r"the program in its code block: the program defines no constraint"),
])
def test_bad_vlm_answers_are_named(scene, files, tmp_path, text, match):
    f = tmp_path / "answer.txt"
    f.write_text(text)
    store = tmp_path / "store"
    with pytest.raises(SceneImportError, match=r"answer\.txt: vlm answer: " + match):
        import_scene(**_args(scene, files, store, vlm_answer=f))
    assert not store.exists()


def _bad_tracks(tmp_path, files, kind):
    z = dict(np.load(files["tracks2d"]))
    f = tmp_path / f"{kind}.npz"
    if kind == "n":
        z = {k: v[:2] for k, v in z.items()}
    elif kind == "k":
        z = {"tracks": z["tracks"][:, :, :5], "visibility": z["visibility"][:, :, :5]}
    elif kind == "t":
        z = {k: v[:, :30] for k, v in z.items()}
    elif kind == "nan":
        z["tracks"][1, 3, 2, 0] = np.nan
    elif kind == "novis":
        z = {"tracks": z["tracks"]}
    elif kind == "order":
        z = {k: v[:, :, ::-1] for k, v in z.items()}
    np.savez(f, **z)
    return f


@pytest.mark.parametrize("kind, match", [
    ("n", r"2d tracks: tracks: 2 rollouts \(axis 0 of \(2, 37, 12, 2\)\); expected N = 3"),
    ("k", r"2d tracks: tracks: rollout 'rollout_0': 5 keypoints; expected K = 12"),
    ("t", r"2d tracks: tracks: rollout 'rollout_0': 30 frames; expected T = 24 .* or the video's own 37 frames"),
    ("nan", r"2d tracks: tracks: rollout 'rollout_1': non-finite"),
    ("novis", r"2d tracks: no array named 'visibility' or 'pred_visibility'"),
    ("order", r"2d tracks: tracks: rollout 'rollout_0': frame 0 is a median .* px from the keypoints"),
])
def test_bad_2d_tracks_are_named_before_any_session(scene, files, tmp_path, kind, match):
    f = _bad_tracks(tmp_path, files, kind)
    store = tmp_path / "store"
    with pytest.raises(SceneImportError, match=rf"{kind}\.npz: " + match):
        import_scene(**_args(scene, files, store, tracks2d=f))
    assert not store.exists()


@pytest.mark.parametrize("kind, match", [
    ("mm", r"\|coordinate\| up to .*; expected metres .* millimetres\? divide by 1000"),
    ("nan", r"frame 3, keypoint 2 is valid but not finite"),
    ("camera", r"frame 0 is a median .* cm from the keypoints .* world frame"),
])
def test_bad_3d_tracks_are_named(scene, files, tmp_path, kind, match):
    z = dict(np.load(files["tracks3d"]))
    if kind == "mm":
        z["xyz"] = z["xyz"] * 1000.0
    elif kind == "nan":
        z["xyz"][0, 3, 2] = np.nan
    else:  # camera-frame positions given for a calibrated scene
        T_cw = np.linalg.inv(scene.obs.camera.T_world_cam)
        z["xyz"] = z["xyz"] @ T_cw[:3, :3].T + T_cw[:3, 3]
    f = tmp_path / "t3.npz"
    np.savez(f, **z)
    with pytest.raises(SceneImportError, match=r"t3\.npz: 3d tracks: xyz: rollout 'rollout_0': " + match):
        import_scene(**_args(scene, files, tmp_path / "store", tracks3d=f))


def test_imports_that_lack_what_they_refer_to(scene, files, tmp_path):
    with pytest.raises(SceneImportError, match=r"scores\.json: scores: one per rollout video.*--rollouts"):
        import_scene(**_args(scene, files, tmp_path, rollouts=None, scores=files["scores"]))
    with pytest.raises(SceneImportError, match=r"tracks2d\.npz: 2d tracks: .*give --masks or --sam"):
        import_scene(**_args(scene, files, tmp_path, masks=(), tracks2d=files["tracks2d"]))
    with pytest.raises(SceneImportError, match=r"answer\.txt: vlm answer: give either --constraints or --vlm-answer"):
        import_scene(**_args(scene, files, tmp_path, constraints=files["answer"], vlm_answer=files["answer"]))
    assert not any(tmp_path.iterdir())


def test_edited_keypoints_are_refused_by_the_imported_tracks(files):
    tr = ImportedTracks2D(uv=np.zeros((1, 2, 3, 2)), visible=np.ones((1, 2, 3), bool), query_uv=np.zeros((3, 2)))

    class R:
        index, frames = 0, np.zeros((2, 4, 4, 3), np.uint8)

    assert tr.track(R, np.zeros((3, 2)), StageContext()).backend == "import:tracks2d"
    with pytest.raises(ValueError, match=r"K = 3 keypoints; the keypoints stage now has 4"):
        tr.track(R, np.zeros((4, 2)), StageContext())
    with pytest.raises(ValueError, match=r"keypoint 1 moved 5\.0 px"):
        tr.track(R, np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 0.0]]), StageContext())


def test_cli_flags(scene, files, tmp_path, capsys):
    argv = ["import", "--rgb", str(scene.rgb), "--depth", str(scene.depth_png), "--intrinsics", str(scene.K_txt),
            "--extrinsics", str(scene.T_txt), "--instruction", scene.obs.instruction, "--masks", *map(str, scene.masks),
            "--rollouts", str(files["videos"]), "--frames", str(T), "--tracks3d", str(files["tracks3d"]),
            "--scores", str(files["scores"]), "--vlm-answer", str(files["answer"]), "--store", str(tmp_path), "--json"]
    assert main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    res = json.loads(out[-1])
    assert res["imported"]["depth"] == "import:tracks3d" and res["stages"]["depth"] == "done"
    assert any(line.startswith("imported  plausibility: import:scores") for line in out)


def test_3d_tracks_as_a_plain_npy_of_the_videos_own_frames(scene, files, tmp_path):
    xyz, _ = truth_tracks(scene, files["kp"])  # (N, 37, K, 3): the videos' own frame count, no validity
    f = tmp_path / "xyz.npy"
    np.save(f, xyz)
    res = import_scene(**_args(scene, files, tmp_path / "store", tracks3d=f))
    session = Session.load(res["session"])
    entry = session.load_json(STAGES_JSON)["stages"]["depth"]
    assert entry["time"] == ["source-indices"] * 3 and entry["held_values"] == [0, 0, 0]
    stored = np.load(session.path / "import/tracks3d.npz")
    idx = resample_plan(37, (400, 300), T, (320, 240))["indices"]
    np.testing.assert_array_equal(stored["xyz"], xyz[:, idx])
    assert stored["valid"].all()
    assert res["stages"]["tracking"] == res["stages"]["depth"] == "done"
