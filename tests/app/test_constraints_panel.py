"""The constraints panel driven through its GUI handles on a real headless ViserServer.

Editing live: versions kept (none overwritten, every one stored in the session), errors shown next
to the constraint they belong to, the diff views, the on/off toggle, two browsers applying at once,
and on the embedded tabletop an edit that rejects the accepted rollout making another one accepted.
"""

from __future__ import annotations

import numpy as np
import pytest

from emboalign_viz.app.opening import demo_state
from emboalign_viz.app.panels.annotate import label_context
from emboalign_viz.app.program_edits import ProgramEdit, original_program, unified_diff
from emboalign_viz.app.server import serve
from emboalign_viz.store import Session
from emboalign_viz.store.annotations import Annotation, AnnotationStore, annotation_context
from pipeline.core.config import PipelineConfig
from tests.app.synthetic_trial import wait_for

EDITED = '''def above(end_effector, keypoints):
    """green above red, by 6 cm"""
    return keypoints[2, 2] + 0.06 - keypoints[0, 2]


def stage1_path_constraint2(end_effector, keypoints):
    """the gripper stays below 1 m"""
    return end_effector[2] - 1.0
'''

BROKEN_ONE = '''def above(end_effector, keypoints):
    """green above red"""
    return keypoints[2, 2] + 0.05 - keypoints[0, 2]


def stage1_path_constraint2(end_effector, keypoints):
    """imports are refused"""
    import os
    return 0.0
'''

RAISES = '''def above(end_effector, keypoints):
    """raises at run time"""
    return keypoints[99, 2]


def stage1_path_constraint2(end_effector, keypoints):
    """NaN everywhere"""
    return np.nan
'''


def click(button) -> None:
    button.value = True


def _ready(make_app):
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    return app, app.view_for_server()


def _apply(view, source: str | None = None, **numbers) -> None:
    state = view.state
    n = len(state.edit_results)
    if source is not None:
        view.constraints.editor.value = source
    for k, v in numbers.items():
        getattr(view.constraints, k).value = v
    click(view.constraints.apply_button)
    assert wait_for(lambda: len(state.edit_results) > n and not state.busy, 30)


def test_apply_stores_a_new_version_and_shows_diffs(make_app):
    app, view = _ready(make_app)
    state = app.state
    panel = view.constraints
    v0 = state.trial.program.version
    original = state.trial.program.source
    assert panel.editor.value == original
    assert "Program **v1**" in panel.header.content
    _apply(view, EDITED)
    prog = state.trial.program
    assert prog.version == v0 + 1 and prog.origin == "edit" and prog.parent_version == v0
    assert [p.version for p in state.trial.programs] == [v0, v0 + 1]  # none overwritten
    assert state.trial.programs[0].source == original
    # Stored in the session as a new version of the constraints stage.
    recs = [r for r in state.session.records("constraints") if r.state == "done"]
    assert len(recs) >= 2 and state.session.load_output("constraints", recs[-1].version).source == EDITED
    # The constraint list follows the new program: docstring, scope, a toggle each.
    assert panel._spec_names == ("above", "stage1_path_constraint2") and len(panel._rows) == 2
    md = panel._rows[1][0].content
    assert "the gripper stays below 1 m" in md and "path of stage 1" in md and "scoped" in md
    # Selection, and what followed, ran again under the new version.
    res = state.edit_results[-1]
    assert res.new_program and res.recomputed and res.reran[0] == "selection"
    assert "optimize" in res.reran
    # Diffs: against the previous version, and against the original VLM program.
    panel.diff_pick.value = "previous version"
    assert "```diff" in panel.diff.content and "+    return end_effector[2] - 1.0" in panel.diff.content
    assert "-    return keypoints[2, 2] + 0.05 - keypoints[0, 2]" in panel.diff.content
    _apply(view, EDITED.replace("1.0\n", "0.9\n"))
    panel.diff_pick.value = "previous version"
    assert "-    return end_effector[2] - 1.0" in panel.diff.content
    assert "+    return end_effector[2] - 0.9" in panel.diff.content
    assert f"v{v0 + 2} vs previous version v{v0 + 1}" in panel.diff.content
    panel.diff_pick.value = "original VLM program"
    assert f"vs the original VLM program v{v0}" in panel.diff.content
    assert "+    return end_effector[2] - 0.9" in panel.diff.content
    assert original_program(state.trial.programs).version == v0
    # Versions table lists all three, newest active.
    assert "v3 **(active)**" in panel.versions.content and "| v1 | vlm |" in panel.versions.content


def test_compile_error_shows_next_to_its_constraint(make_app):
    app, view = _ready(make_app)
    _apply(view, BROKEN_ONE)
    prog = app.state.trial.program
    bad = next(c for c in prog.constraints if c.name == "stage1_path_constraint2")
    assert bad.error and "import" in bad.error.lower()
    rows = dict(zip(view.constraints._spec_names, (md.content for md, _ in view.constraints._rows)))
    assert "⚠ **error:**" in rows["stage1_path_constraint2"]
    assert "⚠" not in rows["above"]
    assert "constraint(s) with errors" in app.state.edit_results[-1].summary()
    # The good constraint still counts: selection ran under the new version.
    assert app.state.edit_results[-1].recomputed


def test_a_program_that_does_not_parse_is_kept_but_not_recomputed(make_app):
    app, view = _ready(make_app)
    v = app.state.trial.program.version
    _apply(view, "def above(end_effector, keypoints):\n    return (\n")
    res = app.state.edit_results[-1]
    assert app.state.trial.program.version == v + 1  # the broken version is stored too
    assert not res.recomputed and res.error and "syntax error" in res.error
    assert view.constraints.program_error.visible and "syntax error" in view.constraints.program_error.content
    assert "Stored, not recomputed" in view.constraints.status.content
    assert app.state.trial.state("selection") == "stale"
    # Fixing it recomputes.
    _apply(view, EDITED)
    assert app.state.edit_results[-1].recomputed and app.state.trial.state("selection") == "done"


def test_toggle_is_a_new_version_with_the_flag_stored(make_app):
    app, view = _ready(make_app)
    _apply(view, EDITED)
    v = app.state.trial.program.version
    md, cb = view.constraints._rows[1]
    n = len(app.state.edit_results)
    cb.value = False  # switch stage1_path_constraint2 off
    assert wait_for(lambda: len(app.state.edit_results) > n and not app.state.busy, 30)
    prog = app.state.trial.program
    assert prog.version == v + 1 and prog.source == EDITED
    assert [c.enabled for c in prog.constraints] == [True, False]
    assert not app.state.trial.scope_mask()[:, 1].any()
    assert "**off**" in view.constraints._rows[1][0].content
    stored = app.state.session.load_output("constraints")
    assert [c.enabled for c in stored.constraints] == [True, False]
    view.constraints.diff_pick.value = "previous version"
    assert "switched off: `stage1_path_constraint2`" in view.constraints.diff.content


def test_eps_and_lambda_are_applied_like_the_program(make_app):
    app, view = _ready(make_app)
    before = app.state.trial.config
    _apply(view, eps=0.05, lam=2.5)
    cfg = app.state.trial.config
    assert cfg.eps == 0.05 and cfg.optimize.lam == 2.5
    res = app.state.edit_results[-1]
    assert not res.new_program
    assert res.config_changes == {"eps": (before.eps, 0.05), "lam": (before.optimize.lam, 2.5)}
    assert "selection" in res.reran and "optimize" in res.reran
    assert "eps **0.05**" in view.constraints.header.content
    # The edit persists: the session's config (what a reopen and `report` read) follows the trial's,
    # so the annotate panel and the report judge a label "outdated" against the same parameters.

    reloaded = Session.load(app.state.session.path)
    assert reloaded.config.eps == 0.05 and reloaded.config.optimize.lam == 2.5
    assert reloaded.manifest["config_initial"]["eps"] == before.eps

    version, params = label_context(app.state)
    label = Annotation(app.state.session.session_id, "me", "failure", "other", constraint_version=version, params=params)
    assert not AnnotationStore.is_outdated(label, *annotation_context(reloaded))  # the report agrees
    assert AnnotationStore.is_outdated(label, version, before)  # and a label under the old eps is outdated


def test_two_browsers_apply_at_once_both_versions_kept_last_active(make_app):
    app, view = _ready(make_app)
    state = app.state
    v = state.trial.program.version
    n = len(state.edit_results)
    a = EDITED
    b = EDITED.replace("1.0\n", "0.8\n")
    assert state.submit_program_edit(ProgramEdit(source=a, client_id=1))[0]
    assert state.submit_program_edit(ProgramEdit(source=b, client_id=2))[0]  # queued, never refused
    assert wait_for(lambda: len(state.edit_results) == n + 2 and not state.busy, 30)
    sources = [p.source for p in state.trial.programs]
    assert sources[-2:] == [a, b] and state.trial.program.source == b
    assert state.trial.program.version == v + 2
    # The server-side view (client -1) was told of both, each marked as from another browser.
    assert "applied from another browser" in view.constraints.status.content
    assert f"program v{v + 2} active" in view.constraints.status.content
    # The view's editor follows the active version (it held no draft).
    assert view.constraints.editor.value == b


def test_a_draft_is_kept_when_another_browser_applies(make_app):
    app, view = _ready(make_app)
    view.constraints.editor.value = "# my draft\n" + EDITED
    n = len(app.state.edit_results)
    app.state.submit_program_edit(ProgramEdit(source=EDITED, client_id=7))
    assert wait_for(lambda: len(app.state.edit_results) > n and not app.state.busy, 30)
    assert view.constraints.editor.value.startswith("# my draft")
    assert "draft that differs" in view.constraints.status.content
    view.constraints.diff_pick.value = "editor draft"
    assert "+# my draft" in view.constraints.diff.content


def test_a_constraint_that_raises_or_returns_nan_is_shown_not_fatal(make_app):
    app, view = _ready(make_app)
    _apply(view, RAISES)
    res = app.state.edit_results[-1]
    assert res.recomputed
    sel = app.state.output("selection")
    assert sel is not None
    view.constraints.plot_pick.value = "stage1_path_constraint2"
    assert "NaN" in view.constraints.plot_text.content


def test_unified_diff_is_empty_for_equal_sources():
    assert unified_diff("a\n", "a\n", "x", "y") == ""
    assert "+b" in unified_diff("a\n", "a\nb", "x", "y")


# ----------------------------------------------------------------------------------------------
# The embedded tabletop: an edit that rejects the accepted rollout makes another one accepted
# ----------------------------------------------------------------------------------------------


@pytest.fixture
def real_app(tmp_path, server):
    state = demo_state(store=tmp_path, config=PipelineConfig(n_rollouts=6, n_frames=24, lift_all=True))
    app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
    state.submit("all")
    assert state.wait_idle(240)
    yield app
    app._stop.set()
    state.close()


def rejecting_constraint(state, accepted: int, eps: float) -> tuple[str, int]:
    """A goal constraint that only the accepted rollout's grasped keypoint violates (cost 100 eps).

    Returns (source to append, the rollout that satisfies it by the widest margin).
    """
    trial = state.trial
    k = trial.program.grasp_keypoint
    k = 0 if k is None else k
    end = {tr.rollout: tr.xyz[-1, k] for tr in trial.outputs["depth"].tracks}
    sel = trial.outputs["selection"]
    finite = [c.rollout for c in sel.costs if np.isfinite(c.total) and c.rollout != accepted]
    b = max(finite, key=lambda i: np.linalg.norm(end[i] - end[accepted]))
    d = float(np.linalg.norm(end[b] - end[accepted]))
    assert d > 1e-4, "two rollouts end at the same place"
    r = d / 2
    scale = float(10 * np.sqrt(eps) / r)
    x, y, z = (float(v) for v in end[accepted])
    src = (f"\n\ndef stage1_subgoal_constraint9(end_effector, keypoints):\n"
           f'    """keypoint {k} does not end where rollout {accepted} puts it"""\n'
           f"    return {scale!r} * ({r!r} - np.linalg.norm(keypoints[{k}] - np.array([{x!r}, {y!r}, {z!r}])))\n")
    return src, b


def test_an_edit_that_rejects_the_accepted_rollout_accepts_another(real_app):
    state = real_app.state
    view = real_app.view_for_server()
    sel = state.output("selection")
    finite = [c.total for c in sel.costs if np.isfinite(c.total)]
    assert len(finite) >= 2, "need two rollouts with finite costs"
    # 1. eps so that every finite-cost rollout passes: the most plausible of them is accepted.
    eps = float(max(finite) * 1.5 + 1e-6)
    _apply(view, eps=eps)
    res = state.edit_results[-1]
    first = state.output("selection").selection.accepted
    assert first is not None and (res.accepted_before == first or first in res.newly_accepted)
    # 2. A constraint that only the accepted rollout violates: another one is accepted.
    extra, other = rejecting_constraint(state, first, eps)
    _apply(view, state.trial.program.source + extra)
    res = state.edit_results[-1]
    now = state.output("selection").selection.accepted
    assert now is not None and now != first
    assert res.newly_rejected == (first,) and now in res.newly_accepted
    assert "newly accepted" in view.constraints.costs.content and "newly rejected" in view.constraints.costs.content
    assert "stage1_subgoal_constraint9" in view.constraints.plot_pick.options
    # Downstream followed: grasp ran again for the new rollout, then (if it found a grasp) the
    # trajectory was retargeted from it and optimized again.
    assert "grasp" in res.reran
    if state.trial.state("grasp") == "done":
        assert state.output("retarget").source == f"retarget:{now}"
        assert state.output("optimize") is not None
    else:
        assert state.trial.records["grasp"].error  # a failure is shown, not raised
    # The violation plot has the selected rollout, xi0 and xi* (and the zero line).
    view.constraints.plot_pick.value = "stage1_subgoal_constraint9"
    labels = [s["label"] for s in view.constraints.plot.series]
    assert labels[0] == "t" and f"rollout {now}" in labels and labels[-1].startswith("0 ")
    if state.output("optimize") is not None:
        assert "xi0" in labels and "xi*" in labels
