"""`emboalign-viz import`: a session from files that the app opens and the later stages run on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from emboalign_viz.app.restore import trial_from_session
from emboalign_viz.cli.imports import import_scene
from emboalign_viz.cli.main import main
from emboalign_viz.store import Session, validate_session
from pipeline.observation.files import SceneImportError


def _args(scene, store, **kw):
    a = dict(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, instruction=scene.obs.instruction,
             store=store)
    a.update(kw)
    return a


def test_import_round_trip_opens_like_any_session(scene, tmp_path):
    res = import_scene(**_args(scene, tmp_path, extrinsics=scene.T_txt, masks=scene.masks))
    assert (res["width"], res["height"]) == (320, 240)
    assert res["points"] == int(np.count_nonzero(scene.obs.depth > 0))
    assert res["depth_median_m"] == pytest.approx(float(np.median(scene.obs.depth[scene.obs.depth > 0])), abs=6e-4)
    assert res["camera_framed"] is False and res["masks"] == 2 and res["rollouts"] == 0 and res["errors"] == []
    assert res["keypoints"] > 0
    session = Session.load(res["session"])
    assert session.manifest["task"] is None and session.manifest["camera_framed"] is False
    assert validate_session(session.path) == []
    obs = session.load_output("observation")
    np.testing.assert_allclose(obs.camera.K, scene.obs.camera.K)
    np.testing.assert_allclose(obs.camera.T_world_cam, scene.obs.camera.T_world_cam)
    assert np.max(np.abs(obs.depth - scene.obs.depth)) <= 0.0005 + 1e-6
    assert session.latest_record("observation", "done").backend == "import:files"
    kp = session.load_output("keypoints")
    assert (session.path / "keypoints" / "v1" / "annotated.png").is_file()
    assert kp.annotated_rgb.shape == (240, 320, 3) and not np.array_equal(kp.annotated_rgb, obs.rgb)
    trial = trial_from_session(session)
    try:
        assert trial.world is None and trial.state("observation") == "done" and trial.state("keypoints") == "done"
        assert trial.next_stage() == "constraints"
        assert np.array_equal(trial.outputs["keypoints"].uv, kp.uv)
    finally:
        trial.close()


def test_camera_framed_import_without_extrinsics(scene, tmp_path):
    res = import_scene(**_args(scene, tmp_path, depth=scene.depth_npy, depth_format="npy-m", intrinsics=scene.K_json))
    assert res["camera_framed"] is True and res["masks"] == 0 and res["keypoints"] == 0
    session = Session.load(res["session"])
    assert session.manifest["camera_framed"] is True
    obs = session.load_output("observation")
    assert np.array_equal(obs.camera.T_world_cam, np.eye(4)) and np.array_equal(obs.depth, scene.obs.depth)
    # Inspectable, not dispatchable: the robot pre-flight's calibration check refuses it.
    from emboalign_viz.app.restore import session_calibrated

    trial = trial_from_session(session)
    try:
        assert session_calibrated(session, trial) is False
    finally:
        trial.close()
    calibrated = Session.load(import_scene(**_args(scene, tmp_path, extrinsics=scene.T_txt))["session"])
    trial = trial_from_session(calibrated)
    try:
        assert session_calibrated(calibrated, trial) is True
    finally:
        trial.close()


def test_bad_input_fails_before_any_session_is_written(scene, tmp_path, rollout_files):
    store = tmp_path / "store"
    bad_video = tmp_path / "bad_videos"
    bad_video.mkdir()
    (bad_video / "a.mp4").write_bytes(b"")
    with pytest.raises(SceneImportError, match=r"a\.mp4: video: an empty file"):
        import_scene(**_args(scene, store, rollouts=bad_video))
    with pytest.raises(SceneImportError, match=r"depth\.npy: depth: .*npy-m"):
        import_scene(**_args(scene, store, depth=scene.depth_npy))
    with pytest.raises(SceneImportError, match=r"missing\.py: constraints: no such file"):
        import_scene(**_args(scene, store, constraints=tmp_path / "missing.py"))
    assert not store.exists() or not any(store.iterdir())


def test_cli_json_last_line_and_error_exit(scene, tmp_path, capsys):
    argv = ["import", "--rgb", str(scene.rgb), "--depth", str(scene.depth_png), "--intrinsics", str(scene.K_txt),
            "--instruction", "stack the green block on the red block", "--masks", *map(str, scene.masks),
            "--store", str(tmp_path), "--json"]
    assert main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    res = json.loads(out[-1])
    for key in ("session", "width", "height", "points", "depth_median_m", "camera_framed", "rollouts", "masks"):
        assert key in res
    assert res["camera_framed"] is True and res["masks"] == 2 and res["points"] == 76800
    bad = ["import", "--rgb", str(scene.rgb), "--depth", str(scene.depth_png), "--intrinsics", str(scene.K_txt),
           "--instruction", "x", "--masks", str(scene.labels), "--depth-format", "raw-u16-mm", "--store", str(tmp_path)]
    assert main(bad) == 2
    err = capsys.readouterr().err
    assert "emboalign-viz import: error:" in err and "depth.png: size:" in err and "--size" in err


def test_rollouts_and_program_run_to_selection_after_reopening(scene, rollout_files, program_file, tmp_path):
    videos, depth = rollout_files
    res = import_scene(**_args(scene, tmp_path, extrinsics=scene.T_txt, masks=scene.masks, rollouts=videos,
                               rollout_depth=depth, constraints=program_file, frames=24))
    assert res["rollouts"] == 3 and res["frames"] == 24 and res["constraints"] == 1 and res["errors"] == []
    assert res["backends"]["rollouts"] == "folder:videos"
    session = Session.load(res["session"])
    rec = session.load_json("import/rollouts.json")
    assert rec["folder"] == str(videos.resolve()) and rec["depth_folder"] == str(depth.resolve())
    assert [v["source_frames"] for v in rec["videos"]] == [37, 37, 37] and len(rec["videos"][0]["indices"]) == 24
    assert session.latest_record("constraints", "done").origin == "import"
    stored = session.load_output("rollouts")
    trial = trial_from_session(session)
    try:
        assert trial.backends.names["video"] == "folder:videos" and trial.backends.names["depth"] == "files:video_depth"
        for s in ("observation", "keypoints", "constraints", "rollouts"):
            assert trial.state(s) == "done", s
        assert trial.outputs["rollouts"].count == 3
        assert np.array_equal(trial.outputs["rollouts"].rollouts[2].frames, stored.rollouts[2].frames)
        assert trial.run_stage("rollouts").state == "reused", "the re-created backend keeps the fingerprint"
        for s in ("plausibility", "tracking", "depth", "selection"):
            r = trial.run_stage(s)
            assert r.state == "done", (s, r.error)
        sel = trial.outputs["selection"].selection
        lifted = trial.outputs["depth"].tracks
        assert len(sel.lifted_order) >= 1 and all(np.isfinite(c.total) for c in trial.outputs["selection"].costs)
        # Lifting with the files' depth puts the first frame's keypoints where the observation has them.
        kp = trial.outputs["keypoints"]
        err = np.linalg.norm(lifted[0].xyz[0] - kp.xyz, axis=1)[lifted[0].valid[0]]
        assert np.median(err) < 0.02
        assert trial.outputs["depth"].tracks[0].backend == "files:video_depth"
    finally:
        trial.close()


def test_without_rollout_depth_tracking_runs_and_depth_needs_a_backend(scene, rollout_files, program_file, tmp_path):
    videos, _ = rollout_files
    res = import_scene(**_args(scene, tmp_path, extrinsics=scene.T_txt, masks=scene.masks, rollouts=videos,
                               constraints=program_file, frames=16))
    trial = trial_from_session(Session.load(res["session"]))
    try:
        assert trial.run_stage("plausibility").state == "done"  # tracking follows the s_vis order
        assert trial.run_stage("tracking").state == "done"
        tr = trial.outputs["tracking"].tracks[0]
        assert tr.uv.shape == (16, trial.outputs["keypoints"].count, 2)
        rec = trial.run_stage("depth")
        assert rec.state == "needs-input" and rec.error is None
        assert "No depth for the rollout videos" in rec.note and "--rollout-depth DIR" in rec.note
        assert trial.run_stage("selection").state == "skipped"
        assert trial.records["selection"].note == "upstream depth needs input"
    finally:
        trial.close()


def test_an_imported_session_in_the_app_runs_all_and_every_panel_draws(scene, rollout_files, program_file, tmp_path):
    """The app on an imported session (no simulator world): Run all, then every panel of a view updates."""
    import viser

    from emboalign_viz.app.opening import open_state
    from emboalign_viz.app.server import serve

    videos, depth = rollout_files
    res = import_scene(**_args(scene, tmp_path, extrinsics=scene.T_txt, masks=scene.masks, rollouts=videos,
                               rollout_depth=depth, constraints=program_file, frames=24))
    state = open_state(res["session"])
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = serve(state, server, url="")
    try:
        view = app.view_for_server()
        assert state.trial.world is None
        # What this test checks is that every panel draws an imported session through to the robot. The
        # three rollouts all miss the recorded program's end state as the embedded tracker lifts them (the
        # tracking targets of issue 10 are open), so the cheapest one goes on: the min-cost fallback.
        state.trial.set_config(fallback="min-cost")
        state.submit("all")
        assert state.wait_idle(120)
        states = {s: state.trial.state(s) for s in ("selection", "grasp", "retarget", "optimize", "execute")}
        assert states["selection"] == "done", state.trial.records["selection"]
        # Execute on an imported scene: the plan and its pre-flight on the Nova 2 model, named as such.
        assert states["execute"] == "done", state.trial.records["execute"]
        verdict = state.trial.outputs["execute"].verdict
        assert verdict.source == "plan-only" and verdict.details["judged"] is False
        assert state.session.verdicts() == []
        assert "plan-only" in view.stages.table.content
        view.update_all()
        # The header names the imported scene, never the embedded task's defaults.
        assert f"scene **{scene.root.name}** (imported)" in view.header.content
        assert "task" not in view.header.content and "seed" not in view.header.content
        view.time.set_frame(5)
        view.robot.run_preflight()  # calibrated: extrinsics were given
        assert app.robot.prepared is not None and app.robot.prepared.preflight.by_name("calibration").ok
        assert state.last_error is None, state.last_error
        assert "Rollout" in view.rollouts.decision.content
    finally:
        app._stop.set()
        app.robot.close()
        state.close()
        server.stop()
