"""Compare with...: another selection version of the session, another session of the scene, and the
refusal of another task; and in a real Chromium, two trajectories that follow one time slider."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from emboalign_viz.app.program_edits import ProgramEdit
from emboalign_viz.app.restore import trial_from_session
from emboalign_viz.app.server import serve
from emboalign_viz.app.state import AppState
from emboalign_viz.runner import run_headless
from emboalign_viz.store import Session
from pipeline.core.config import PipelineConfig
from tests.app.synthetic_trial import open_page, wait_for

SMALL = dict(n_rollouts=6, n_frames=24, lift_all=True)


def _pair(root):
    cfg = PipelineConfig(task="stack", seed=0, **SMALL)
    a = run_headless(cfg, store=root, rerun=True)
    b = run_headless(replace(cfg, optimize=replace(cfg.optimize, lam=cfg.optimize.lam * 1e3)), store=root, rerun=True)
    return Session.load(a["session"]), Session.load(b["session"])


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("cmp")
    return _pair(root)


def _open(session, server):
    state = AppState(trial_from_session(session), session)
    return state, serve(state, server, url="")


def test_compare_with_another_session_of_the_scene(pair, server):
    a, b = pair
    state, app = _open(a, server)
    try:
        cmp = app.view_for_server().compare
        label = next(k for k, v in cmp._choices.items() if v == str(b.path))
        ok, msg = cmp.compare_with(cmp._choices[label])
        assert ok, msg
        assert {"xi_opt", "xi0", "tracks", "now"} <= set(cmp._handles)
        xi_b = b.load_output("optimize").trajectory.T_world_ee[:, :3, 3]
        assert np.allclose(np.asarray(cmp._handles["xi_opt"].points), xi_b, atol=1e-6)
        d = cmp.diff
        assert d.accepted[0] == d.accepted[1] and "optimize" in d.stages_differ and "selection" not in d.stages_differ
        assert "rerun " in cmp.rerun.content and str(a.path / "recording.rrd") in cmp.rerun.content \
            and str(b.path / "recording.rrd") in cmp.rerun.content
        assert cmp.rollout_plot.visible and cmp.opt_plot.visible
        # both follow the one time slider: B's points and the plots' dots move to the frame
        state.client(app.view_for_server().client_id).frame = 5
        cmp.redraw_frame()
        acc = b.load_output("selection").selection.accepted
        want = b.load_output("depth").get(acc).xyz[5]
        assert np.allclose(np.asarray(cmp._handles["now"].points), want[np.isfinite(want).all(1)], atol=5e-4)
        cursor = cmp.rollout_plot.data[3]
        assert np.flatnonzero(cursor).tolist() == [5] and "t = 5" in cmp.rollout_plot.title
        assert all(np.isfinite(np.asarray(c)).all() for c in cmp.opt_plot.data)
        cmp.clear()
        assert cmp._handles == {} and not cmp.rollout_plot.visible
    finally:
        app._stop.set()
        state.close()


def test_compare_with_an_earlier_selection_version_and_refuse_another_task(pair, server, tmp_path):
    a, _ = pair
    state, app = _open(a, server)
    try:
        state.submit_program_edit(ProgramEdit(eps=1e-9))
        assert state.wait_idle(120) and state.trial.accepted_rollout() is None
        cmp = app.view_for_server().compare
        cmp.refresh_choices()
        v1 = next(k for k in cmp._choices if k.startswith("this session @ selection v1"))
        assert cmp.compare_with(cmp._choices[v1])[0]
        assert cmp.diff.accepted[0] is None and cmp.diff.accepted[1] is not None  # A: now; B: version 1
        assert [r.rollout for r in cmp.diff.flipped] == [cmp.diff.accepted[1]]
        assert "rejected -> accepted" in cmp.table.content
        other = run_headless(PipelineConfig(task="press", seed=0, n_rollouts=2, n_frames=24), store=tmp_path,
                             rerun=False)
        ok, msg = cmp.compare_with(other["session"])
        assert not ok and "task" in msg and cmp.other is not None  # the earlier comparison stays
    finally:
        app._stop.set()
        state.close()


@pytest.mark.browser
def test_compare_in_the_browser_two_trajectories_follow_the_slider(tmp_path, server, browser_context_factory,
                                                                   artifacts):
    a, b = _pair(tmp_path)
    state = AppState(trial_from_session(a), a)
    app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
    try:
        page = open_page(browser_context_factory(1600, 1000), app.url)
        assert wait_for(lambda: len(app.views) == 1, 10)
        view = next(iter(app.views.values()))
        page.get_by_role("tab", name="Compare").first.click()
        time.sleep(0.3)
        box = page.locator("xpath=//label[normalize-space()='Other run']/ancestor::div[contains(@class, "
                           "'mantine-Flex-root')][1]//input").filter(visible=True).first
        box.click()
        page.get_by_role("option").filter(has_text=b.session_id).first.click()
        page.get_by_role("button", name="Compare", exact=True).first.click()
        assert wait_for(lambda: view.compare.other is not None and "now" in view.compare._handles, 20)
        own = view.scene.plan["xi_opt"].get("line")
        assert own is not None and view.compare._handles["xi_opt"] is not None  # two trajectories in the scene
        frame = page.locator("xpath=//label[normalize-space()='Frame']/ancestor::div[contains(@class, "
                             "'mantine-Flex-root')][1]//input").filter(visible=True).last
        frame.fill("4")
        frame.press("Enter")
        cs = state.client(view.client_id)
        assert wait_for(lambda: cs.frame == 4, 10)
        acc = b.load_output("selection").selection.accepted
        want = b.load_output("depth").get(acc).xyz[4]
        assert wait_for(lambda: np.allclose(np.asarray(view.compare._handles["now"].points),
                                            want[np.isfinite(want).all(1)], atol=5e-4), 10)
        assert np.flatnonzero(view.compare.opt_plot.data[3]).tolist() == [4]
        assert view.scene.now is not None  # A's current points follow the same slider
        page.screenshot(path=str(artifacts / "compare.png"))
    finally:
        app._stop.set()
        state.close()


def test_both_recordings_open_together_on_one_timeline(pair):
    import rerun as rr

    a, b = pair
    ids, timelines = [], []
    for s in (a, b):
        reader = rr.chunk.RrdReader(str(s.path / "recording.rrd"))
        (entry,) = reader.recordings()
        ids.append((entry.application_id, entry.recording_id))
        names = set()
        for chunk in reader.stream():
            names |= {n for n in chunk.to_record_batch().schema.names if ":" not in n}
        timelines.append(names)
    # one application, two recordings (the viewer lists both), the same timelines to scrub them on
    assert ids[0][0] == ids[1][0] and ids[0][1] == a.session_id and ids[1][1] == b.session_id
    assert {"frame", "iteration"} <= timelines[0] & timelines[1]
