"""Editing constraints and stepping the optimizer in a real headless Chromium.

On the embedded tabletop: type an edited constraint that rejects the accepted rollout into the
page's editor, press Apply, and see another rollout accepted in the page. On the synthetic trial:
move the optimizer's iteration slider with the keyboard and see iterate k in the page and the scene.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from emboalign_viz.app.opening import demo_state
from emboalign_viz.app.program_edits import ProgramEdit
from emboalign_viz.app.server import serve
from pipeline.core.config import PipelineConfig
from tests.app.synthetic_trial import open_page, wait_for
from tests.app.test_constraints_panel import rejecting_constraint

pytestmark = pytest.mark.browser


def _visible(page, text: str):
    return page.get_by_text(text).filter(visible=True).first


def _editor(page):
    return page.locator("textarea").filter(has_text="def ").first


def test_apply_an_edit_in_the_page_that_rejects_the_accepted_rollout(tmp_path, server, browser_context_factory,
                                                                     artifacts):
    state = demo_state(store=tmp_path, config=PipelineConfig(n_rollouts=6, n_frames=24, lift_all=True))
    app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
    try:
        state.submit("all")
        assert state.wait_idle(240)
        finite = [c.total for c in state.output("selection").costs if np.isfinite(c.total)]
        assert len(finite) >= 2
        eps = float(max(finite) * 1.5 + 1e-6)
        state.submit_program_edit(ProgramEdit(eps=eps))  # every finite-cost rollout passes
        assert wait_for(lambda: state.edit_results and not state.busy, 120)
        first = state.output("selection").selection.accepted
        assert first is not None
        extra, _ = rejecting_constraint(state, first, eps)

        ctx = browser_context_factory()
        page = open_page(ctx, app.url)
        assert wait_for(lambda: len(app.views) == 1, 10)
        page.get_by_role("tab", name="Constraints").click()
        _visible(page, f"accepted: rollout {first}").wait_for(timeout=10_000)
        editor = _editor(page)
        editor.wait_for(timeout=10_000)
        editor.fill(state.trial.program.source + extra)
        n = len(state.edit_results)
        page.get_by_role("button", name="Apply").first.click()
        assert wait_for(lambda: len(state.edit_results) > n and not state.busy, 120)
        now = state.output("selection").selection.accepted
        assert now is not None and now != first
        # The page shows the new decision and what changed.
        _visible(page, "newly accepted").wait_for(timeout=10_000)
        _visible(page, f"accepted: rollout {now}").wait_for(timeout=10_000)
        assert "stage1_subgoal_constraint9" in page.content()
        time.sleep(0.5)
        page.screenshot(path=str(artifacts / "edit-constraint-applied.png"))
    finally:
        app._stop.set()
        state.close()


def test_move_the_optimizer_slider_in_the_page(make_app, browser_context_factory, artifacts):
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    ctx = browser_context_factory()
    page = open_page(ctx, app.url)
    assert wait_for(lambda: len(app.views) == 1, 10)
    view = next(iter(app.views.values()))
    last = len(app.state.output("optimize").trace.objective) - 1
    page.get_by_role("tab", name="Optimizer").click()
    _visible(page, f"Iterate {last}").wait_for(timeout=10_000)
    thumb = page.locator(f"[role=slider][aria-valuemax='{last}']").first
    thumb.focus()
    page.keyboard.press("ArrowLeft")
    page.keyboard.press("ArrowLeft")
    assert wait_for(lambda: view.optimizer.k == last - 2, 10), view.optimizer.k
    _visible(page, f"Iterate {last - 2}").wait_for(timeout=10_000)
    page.get_by_role("button", name="First").first.click()
    assert wait_for(lambda: view.optimizer.k == 0, 10)
    assert wait_for(lambda: thumb.get_attribute("aria-valuenow") == "0", 10)
    # The iterate is a node of this client's scene in the browser.
    name = view.optimizer.line.name
    assert wait_for(lambda: page.evaluate(
        "(n) => { const m = window.__viserMutable; if (!m) return null;"
        " const r = m.nodeRefFromName; return r ? (n in r || (r.get && r.get(n) !== undefined)) : null; }",
        name) is not False, 5)
    time.sleep(0.5)
    page.screenshot(path=str(artifacts / "optimizer-iterate.png"))
