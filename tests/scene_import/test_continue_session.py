"""`emboalign-viz run --session`: a stored imported session continued headless, to a plan-only verdict
(with extrinsics) or to "needs input" at execute (without); new program and grasp-keypoint versions;
honest stage states and error sentences."""

from __future__ import annotations

import json

import numpy as np

from emboalign_viz.cli.imports import import_scene
from emboalign_viz.cli.main import main
from emboalign_viz.resume import continue_session
from emboalign_viz.runner import summarize
from emboalign_viz.store import Session
from pipeline.core.config import PipelineConfig
from pipeline.graph import Trial
from pipeline.graph.engine import error_sentence
from pipeline.graph.needs import CALIBRATION_HELP, requirements
from pipeline.robot.dispatch import DispatchConfig


def _import(scene, rollout_files, program_file, store, **kw):
    videos, depth = rollout_files
    args = dict(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, instruction=scene.obs.instruction,
                store=store, masks=scene.masks, rollouts=videos, rollout_depth=depth, constraints=program_file,
                frames=24)
    args.update(kw)
    return import_scene(**args)["session"]


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_run_session_with_extrinsics_ends_in_a_plan_only_verdict(scene, rollout_files, program_file, tmp_path,
                                                                 capsys):
    path = _import(scene, rollout_files, program_file, tmp_path, extrinsics=scene.T_txt)
    assert main(["run", "--session", path, "--fallback", "min-cost", "--no-rerun", "--json"]) == 0
    out = _last_json(capsys)
    fresh_keys = set(summarize(Trial(PipelineConfig())))
    assert fresh_keys <= set(out) and "stages" in out
    st = out["stages"]
    assert [st[s]["state"] for s in ("observation", "keypoints", "constraints", "rollouts")] == ["reused"] * 4
    for s in ("plausibility", "tracking", "depth", "selection", "grasp", "retarget", "optimize", "execute"):
        assert st[s]["state"] == "done", (s, st[s])
    assert out["task"] is None and out["scene"] == scene.root.name
    assert out["verdict_source"] == "plan-only" and out["success"] is None  # a plan does not judge the task
    checks = out["preflight"]["checks"]
    names = [c["name"] for c in checks]
    assert {"ik", "joint-limits", "collision", "calibration", "start"} <= set(names)
    assert out["preflight"]["ok"] == all(c["ok"] for c in checks)
    assert out["verdict_word"] == ("PLAN OK" if out["preflight"]["ok"] else "PLAN REFUSED")
    assert out["verdict"].startswith("plan-only: ")
    if not out["preflight"]["ok"]:  # every refusal is named in the reason
        assert all(c["name"] in out["verdict"] for c in checks if not c["ok"])
    session = Session.load(path)
    ex = session.latest_record("execute", "done")
    assert ex.backend == "plan-only" and ex.params == {"executor": "plan-only"}
    assert session.verdicts() == []  # not a judgement of the task: never stored as the trial's outcome
    assert session.config.fallback == "min-cost"  # the edit is kept
    stored = session.load_output("execute")
    assert stored.record["plan_q"].shape[1] == 6 and len(stored.record["plan_t"]) == len(stored.record["plan_q"])

    # Again: everything is up to date, nothing new is written.
    n_records = {s: len(session.records(s)) for s in ("selection", "execute")}
    assert main(["run", "--session", path, "--no-rerun", "--json"]) == 0
    again = _last_json(capsys)
    assert all(v["state"] == "reused" for v in again["stages"].values())
    session = Session.load(path)
    assert {s: len(session.records(s)) for s in n_records} == n_records


def test_run_session_without_extrinsics_stops_at_execute_saying_how_to_calibrate(scene, rollout_files, program_file,
                                                                                 tmp_path, capsys):
    path = _import(scene, rollout_files, program_file, tmp_path)
    assert main(["run", "--session", path, "--fallback", "min-cost", "--no-rerun"]) == 0
    text = capsys.readouterr().out
    assert "needs     execute: The camera-to-base calibration is missing" in text
    assert "--extrinsics FILE" in text and "verdict   not executed" in text
    res = continue_session(path, rerun=False)
    st = res["stages"]
    assert st["optimize"]["state"] == "reused" and st["execute"]["state"] == "needs-input"
    assert st["execute"]["note"] == CALIBRATION_HELP and st["execute"]["error"] is None
    session = Session.load(path)
    last = session.latest_record("execute")
    assert last.state == "not-run" and last.note.startswith("needs input: The camera-to-base calibration")


def test_program_and_grasp_keypoint_become_new_versions(scene, rollout_files, program_file, tmp_path, capsys):
    path = _import(scene, rollout_files, program_file, tmp_path, extrinsics=scene.T_txt)
    res = continue_session(path, rerun=False, config_edits={"fallback": "min-cost"})
    session = Session.load(path)
    g0 = session.load_output("constraints").grasp_keypoint
    grasp_v = session.latest_record("grasp", "done").version
    kp = session.load_output("keypoints")
    other = next(k for k in range(kp.count) if kp.object_names[k] != kp.object_names[g0])
    assert main(["run", "--session", path, "--grasp-keypoint", str(other), "--no-rerun", "--json"]) == 0
    out = _last_json(capsys)
    session = Session.load(path)
    prog = session.load_output("constraints")
    assert prog.version == 2 and prog.grasp_keypoint == other and f"grasp_keypoint = {other}" in prog.source
    assert prog.source.count("grasp_keypoint =") == 1  # the line was rewritten, not added
    assert out["stages"]["constraints"]["state"] == "reused"  # set before the run, stored as version 2
    assert out["stages"]["grasp"]["state"] == "done"
    g = session.load_output("grasp")
    assert session.latest_record("grasp", "done").version == grasp_v + 1 and g.object_name == kp.object_names[other]
    assert res["stages"]["grasp"]["state"] == "done"

    new_prog = tmp_path / "p2.py"
    new_prog.write_text(prog.source.replace(f"grasp_keypoint = {other}", f"grasp_keypoint = {g0}"))
    continue_session(path, program=new_prog, rerun=False)
    session = Session.load(path)
    assert session.load_output("constraints").version == 3
    assert session.latest_record("constraints", "done").origin == "import"
    assert session.load_output("grasp").object_name == kp.object_names[g0]

    broken = tmp_path / "broken.py"
    broken.write_text("def goal(end_effector, keypoints):\n    return (\n")
    assert main(["run", "--session", path, "--program", str(broken)]) == 2
    err = capsys.readouterr().err
    assert "broken.py: the constraint program cannot be used" in err and "line" in err
    assert "the session was not changed" in err
    assert Session.load(path).load_output("constraints").version == 3  # nothing was stored

    assert main(["run", "--session", path, "--grasp-keypoint", "99"]) == 2
    assert f"--grasp-keypoint 99: expected a keypoint index 0..{kp.count - 1}" in capsys.readouterr().err


def test_flags_that_make_a_new_scene_are_refused_with_session(scene, rollout_files, program_file, tmp_path, capsys):
    path = _import(scene, rollout_files, program_file, tmp_path, extrinsics=scene.T_txt)
    assert main(["run", "--session", path, "--task", "pour"]) == 2
    assert "--task makes a new scene" in capsys.readouterr().err
    assert main(["run", "--grasp-keypoint", "1"]) == 2
    assert "--grasp-keypoint applies to a stored session: add --session DIR" in capsys.readouterr().err
    assert main(["run", "--session", str(tmp_path / "nope")]) == 2
    assert "nope" in capsys.readouterr().err


def test_robot_sim_streams_the_plan_to_the_simulated_controller(scene, rollout_files, program_file, tmp_path):
    path = _import(scene, rollout_files, program_file, tmp_path, extrinsics=scene.T_txt)
    # A busy test process starves the 100 ms feedback watchdog; like tests/robot/test_dispatch.py, 0.5 s here.
    res = continue_session(path, rerun=False, robot_sim=DispatchConfig(feedback_timeout_s=0.5),
                           config_edits={"fallback": "min-cost"})
    assert res["verdict_source"] == "simulated-controller" and res["success"] is None
    ex = Session.load(path).load_output("execute")
    v = ex.verdict
    assert v.details["judged"] is False and v.details["plan_ok"] is True
    assert v.details["dispatch"]["outcome"] == "completed", v.reason
    assert len(ex.record["q_feedback"]) > 10 and "not judged" in v.reason
    # The executed joints follow the plan (same start, same end within the dispatch's deviation bound).
    np.testing.assert_allclose(ex.record["q_feedback"][-1], ex.record["plan_q"][-1], atol=0.05)


def test_an_import_without_masks_or_program_says_what_each_stage_needs(scene, tmp_path):
    path = import_scene(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, extrinsics=scene.T_txt,
                        instruction=scene.obs.instruction, store=tmp_path)["session"]
    res = continue_session(path, rerun=False)
    st = res["stages"]
    assert st["observation"]["state"] == "reused"
    assert st["keypoints"]["state"] == "needs-input" and "No object masks yet" in st["keypoints"]["note"]
    assert st["constraints"]["state"] == "skipped" and st["constraints"]["note"] == "upstream keypoints needs input"
    from emboalign_viz.app.restore import trial_from_session

    trial = trial_from_session(Session.load(path))
    try:
        reqs = {r.action: r for r in requirements(trial)}
        assert not reqs["masks"].present and not reqs["program"].present and not reqs["rollouts"].present
        assert not reqs["rollout_depth"].present and reqs["extrinsics"].present
        assert "Write one in the Constraints editor" in reqs["program"].detail
    finally:
        trial.close()


def test_errors_read_as_sentences_without_exception_class_names():
    assert error_sentence("grasp", ValueError("no antipodal pair on the drawer body")) == \
        "No antipodal pair on the drawer body."
    assert error_sentence("depth", RuntimeError("the file is gone (see the log)")) == "The file is gone (see the log)"
    internal = error_sentence("selection", KeyError("rollout_7"))
    assert internal.startswith("The selection stage stopped on an internal error of the tool")
    assert "KeyError" not in internal and "rollout_7" not in internal
    internal = error_sentence("grasp", TypeError("unsupported operand"))
    assert "TypeError" not in internal and "(unsupported operand)" in internal


def test_the_stage_bar_says_needs_input_with_the_sentence_never_done_with_nothing(scene, tmp_path):
    import viser

    from emboalign_viz.app.opening import open_state
    from emboalign_viz.app.server import serve

    path = import_scene(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt,
                        instruction=scene.obs.instruction, store=tmp_path)["session"]
    state = open_state(path)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = serve(state, server, url="")
    try:
        view = app.view_for_server()
        rows = {r.stage: r for r in state.rows()}
        assert rows["keypoints"].state == "needs-input" and "No object masks yet" in rows["keypoints"].note
        assert rows["rollouts"].state == "needs-input" and "No rollout videos" in rows["rollouts"].note
        assert "✋ needs input" in view.stages.table.content and "Draw a box or click points" in view.stages.table.content
        assert "camera-framed (no calibration)" in view.header.content
        state.submit("next")
        assert state.wait_idle(30)
        assert state.trial.state("keypoints") == "needs-input"
        assert state.trial.outputs.get("keypoints") is None  # no empty output stands in for keypoints
        assert "✓ done" not in [line for line in view.stages.table.content.splitlines() if "Keypoints" in line][0]
    finally:
        app._stop.set()
        state.close()
        server.stop()


def test_reopening_loads_every_stage_whose_inputs_are_there_even_past_a_missing_program(scene, rollout_files,
                                                                                         tmp_path):
    from emboalign_viz.app.restore import trial_from_session

    videos, depth = rollout_files
    path = import_scene(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, extrinsics=scene.T_txt,
                        instruction=scene.obs.instruction, store=tmp_path, masks=scene.masks, rollouts=videos,
                        rollout_depth=depth, frames=16)["session"]
    trial = trial_from_session(Session.load(path))
    try:
        # The rollouts read only the observation: they come back although no program was ever given.
        assert trial.state("rollouts") == "done" and trial.outputs["rollouts"].count == 3
        assert trial.state("constraints") == "not-run"
        assert trial.next_stage() == "constraints"
        assert "No constraint program" in trial.missing_input("constraints")
        assert trial.run_stage("plausibility").state == "done"  # reads only the rollouts
    finally:
        trial.close()


def test_other_rollout_files_under_the_same_name_make_what_follows_stale_also_after_reopening(
        scene, rollout_files, program_file, tmp_path):
    from emboalign_viz.app.restore import trial_from_session
    from emboalign_viz.runner import SessionRecorder

    path = _import(scene, rollout_files, program_file, tmp_path, extrinsics=scene.T_txt)
    continue_session(path, rerun=False, config_edits={"fallback": "min-cost"})
    session = Session.load(path)
    trial = trial_from_session(session)
    try:
        assert trial.next_stage() is None
        trial.on_record = SessionRecorder(trial, session)
        trial.new_source("rollouts")  # e.g. the page loaded another folder that is also called "videos"
        assert [trial.state(s) for s in ("observation", "rollouts", "plausibility", "selection", "execute")] == \
            ["done", "stale", "stale", "stale", "stale"]
        assert trial.state("keypoints") == "done" and trial.state("constraints") == "done"
        assert trial.run_stage("rollouts").state == "done"
    finally:
        trial.close()
    session = Session.load(path)
    assert session.latest_record("rollouts", "done").params["source_edit"] == 2
    reopened = trial_from_session(session)
    try:
        assert reopened.state("rollouts") == "done"
        assert reopened.state("plausibility") == "stale" and reopened.state("execute") == "stale"
        assert reopened.next_stage() == "plausibility"
    finally:
        reopened.close()
