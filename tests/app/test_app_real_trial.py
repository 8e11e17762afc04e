"""The app on a real Trial of the embedded tabletop (small N and T), and reopening a stored run."""

from __future__ import annotations

from emboalign_viz.app.opening import demo_state
from emboalign_viz.app.panels.stages import STATE_LABELS
from emboalign_viz.app.restore import stale_in_session, trial_from_session
from emboalign_viz.app.server import serve
from emboalign_viz.app.state import AppState
from emboalign_viz.runner import run_headless
from emboalign_viz.store import Session
from pipeline.core.config import PipelineConfig
from pipeline.core.types import STAGES
from pipeline.keypoints.edits import swap_keypoints

SMALL = dict(n_rollouts=6, n_frames=24)


def test_demo_session_then_run_all_in_the_app(tmp_path, server):
    state = demo_state(store=tmp_path, config=PipelineConfig(**SMALL))
    app = serve(state, server, url="")
    try:
        # The demo starts with the observation loaded and every later stage pending.
        assert state.trial.state("observation") == "done"
        assert all(state.trial.state(s) == "not-run" for s in STAGES[1:])
        view = app.view_for_server()
        assert app.shared.cloud is not None
        assert app.shared.cloud.points.shape[0] > 0.5 * 320 * 240  # the full observation cloud
        view.stages.all_button.value = True
        assert state.wait_idle(240)
        table = view.stages.table.content
        for s in STAGES:
            st = state.trial.state(s)
            assert st in ("done", "reused", "failed", "skipped", "not-run"), (s, st)
            if st == "failed":  # a stage the pipeline cannot run yet says why
                assert state.trial.records[s].error and STATE_LABELS["failed"] in table
        if state.trial.state("rollouts") == "done":
            assert view.rollouts.gallery.visible
            assert len(view.rollouts.select.options) == SMALL["n_rollouts"]
        if state.trial.state("selection") == "done":
            assert "Rollout" in view.rollouts.decision.content
    finally:
        app._stop.set()
        state.close()


def test_open_a_headless_run_shows_what_ran(tmp_path):
    summary = run_headless(PipelineConfig(**SMALL), store=tmp_path, rerun=False)
    session = Session.load(summary["session"])
    trial = trial_from_session(session)
    try:
        seen_gap = False
        for s in STAGES:
            rec = session.latest_record(s)
            stored = None if rec is None else rec.state
            got = trial.state(s)
            if stored == "done" and not seen_gap:
                assert got == "done", s
            else:
                seen_gap = True
                assert got in ("not-run", "failed"), (s, got)
        assert trial.state("observation") == "done"
    finally:
        trial.close()


def test_reopen_after_an_upstream_edit_shows_downstream_stale(tmp_path):
    """A keypoint edit stored after the later stages ran makes them stale when the session reopens."""
    summary = run_headless(PipelineConfig(**SMALL), store=tmp_path, rerun=False)
    session = Session.load(summary["session"])
    assert stale_in_session(session) == {}  # a fresh run: nothing is stale
    ran = [s for s in STAGES if session.latest_record(s, "done") is not None]
    assert "tracking" in ran

    trial = trial_from_session(session)
    state = AppState(trial, session)
    try:
        kp = trial.outputs["keypoints"]
        trial.set_keypoints(swap_keypoints(trial.outputs["observation"], kp, 0, 1), note="swap 0 and 1")
    finally:
        state.close()

    reopened = Session.load(summary["session"])
    assert reopened.latest_record("keypoints", "done").version == 2
    stale = stale_in_session(reopened)
    assert "tracking" in stale and "keypoints" in stale["tracking"]
    assert "constraints" in stale and "selection" in stale  # written for the old keypoints
    assert "observation" not in stale and "keypoints" not in stale and "rollouts" not in stale
    trial2 = trial_from_session(reopened)
    try:
        assert trial2.state("observation") == "done"
        assert trial2.state("keypoints") == "done"
        assert trial2.state("rollouts") == "done"  # rollouts do not read keypoints
        for s in ran:
            if s in stale:
                assert trial2.state(s) == "stale", s
        assert trial2.next_stage() in stale
    finally:
        trial2.close()
