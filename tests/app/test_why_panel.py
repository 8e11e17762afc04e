"""The Rollouts tab's "What would change it": counterfactual badges in the gallery, and "Try" applying
one through the live-edit path so that the decision flips as the explanation said."""

from __future__ import annotations

import time

import numpy as np

from emboalign_viz.app.panels.why import badge, why_markdown
from emboalign_viz.app.restore import trial_from_session
from emboalign_viz.app.server import serve
from emboalign_viz.app.state import AppState
from emboalign_viz.runner import run_headless
from emboalign_viz.store import Session
from pipeline.core.config import PipelineConfig

SMALL = dict(n_rollouts=6, n_frames=24, lift_all=True, eps=1e-9)  # every rollout lifted, none accepted


def _wait(cond, timeout=120.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_try_accepts_the_rollout_at_the_eps_the_panel_names(tmp_path, server):
    out = run_headless(PipelineConfig(task="stack", seed=0, **SMALL), store=tmp_path, rerun=False)
    session = Session.load(out["session"])
    state = AppState(trial_from_session(session), session)
    app = serve(state, server, url="")
    try:
        view = app.view_for_server()
        panel = view.rollouts
        ex = panel.explain_cache.get(state.trial)
        assert ex is not None and ex.accepted is None
        first = ex.rollouts[0]
        assert panel.badges[first.rollout] == badge(first) and panel.badges[first.rollout].startswith("eps>=")
        img_with = panel.gallery.image
        assert isinstance(img_with, np.ndarray) and img_with.shape[0] > 0
        view.select_rollout(first.rollout)
        assert why_markdown(ex, first.rollout) == panel.why.text.content
        assert f"any eps >= {first.cost:.4g}" in panel.why.text.content
        assert panel.why.buttons[0].visible and panel.why.buttons[0].label.startswith("Try: eps")
        ok, _ = panel.why.try_action(0)
        assert ok
        assert _wait(lambda: state.trial.accepted_rollout() == first.rollout and not state.busy)
        # the old program version and config are kept: the edit is a config change, recorded
        assert state.trial.config.eps == first.cost
        assert session.latest_record("selection", "done").version >= 2
        # after the edit the panel explains the new decision
        assert _wait(lambda: "accepted" in panel.why.text.content)
    finally:
        app._stop.set()
        state.close()
