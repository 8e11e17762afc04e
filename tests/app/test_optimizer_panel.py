"""The optimizer panel driven through its GUI handles: plots, iteration slider and step buttons, the
iterate in the client's scene, the violations at k, the solver's message and counts."""

from __future__ import annotations

import numpy as np

from emboalign_viz.app.program_edits import iterate_poses, trajectory_inputs
from emboalign_viz.app.server import ClientView


def click(button) -> None:
    button.value = True


def _optimized(make_app):
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    return app, app.view_for_server()


def test_before_optimize_the_panel_says_so(make_app):
    app = make_app()
    view = app.view_for_server()
    assert view.optimizer.empty.visible and not view.optimizer.slider.visible


def test_plots_message_and_counts(make_app):
    app, view = _optimized(make_app)
    opt = view.optimizer
    tr = app.state.output("optimize").trace
    assert not opt.empty.visible and opt.slider.visible
    assert "Optimization terminated successfully" in opt.summary.content
    assert f"iterations **{tr.nit}**" in opt.summary.content and f"nfev **{tr.nfev}**" in opt.summary.content
    assert f"njev **{tr.njev}**" in opt.summary.content and "evaluator calls" in opt.summary.content
    assert "duration **50 ms**" in opt.summary.content
    np.testing.assert_allclose(opt.objective_plot.data[1], tr.objective)
    assert [s["label"] for s in opt.cost_plot.series] == ["iteration", *tr.constraint_names]
    np.testing.assert_allclose(opt.cost_plot.data[1], tr.constraint_costs[:, 0])
    assert opt.slider.max == len(tr.objective) - 1 and opt.k == len(tr.objective) - 1  # starts at xi*


def test_slider_and_step_buttons_show_iterate_k(make_app):
    app, view = _optimized(make_app)
    opt = view.optimizer
    tr = app.state.output("optimize").trace
    xi0 = app.state.output("retarget")
    opt.slider.value = 1
    assert opt.k == 1
    expected = iterate_poses(xi0, tr.iterates[1])[:, :3, 3]
    np.testing.assert_allclose(opt.line.points[:, 0], expected[:-1], atol=1e-6)
    np.testing.assert_allclose(opt.line.points[:, 1], expected[1:], atol=1e-6)
    assert opt.label.text == "iterate 1"
    assert "**Iterate 1** of 3" in opt.violations.content
    assert f"| `above` | {tr.constraint_costs[1, 0]:.4g} |" in opt.violations.content
    click(opt.next_button)
    assert opt.k == 2 and opt.slider.value == 2
    click(opt.first_button)
    assert opt.k == 0 and opt.slider.value == 0
    np.testing.assert_allclose(opt.iterate_trajectory()[:, :3, 3], tr.iterates[0, :, :3], atol=1e-9)
    click(opt.prev_button)
    assert opt.k == 0  # clipped
    click(opt.last_button)
    assert opt.k == len(tr.objective) - 1 and opt.label.text == f"iterate {opt.k}"
    # The iterate is in this client's subtree of the scene, and can be hidden.
    assert opt.line.name.startswith(f"/client{view.client_id}/")
    opt.show.value = False
    assert not opt.line.visible
    opt.show.value = True
    assert opt.line.visible


def test_two_views_keep_their_own_iteration(make_app):
    app, view = _optimized(make_app)

    other = ClientView(app, app.server, -2)
    view.optimizer.set_iteration(1)
    other.optimizer.set_iteration(3)
    assert view.optimizer.k == 1 and other.optimizer.k == 3
    assert view.optimizer.line.name != other.optimizer.line.name
    other.remove()


def test_trajectory_inputs_move_the_grasped_keypoints_with_the_gripper():
    T = np.repeat(np.eye(4)[None], 3, 0)
    T[:, 0, 3] = [0.0, 0.1, 0.2]
    kp = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    ee, kps = trajectory_inputs(T, kp, np.array([True, False]))
    np.testing.assert_allclose(ee[:, 0], [0.0, 0.1, 0.2])
    np.testing.assert_allclose(kps[:, 0, 0], [0.0, 0.1, 0.2])
    np.testing.assert_allclose(kps[:, 1], np.ones((3, 3)))
