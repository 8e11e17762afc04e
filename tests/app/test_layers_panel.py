"""The 3D view's layers on a real headless ViserServer: defaults, toggles, violation marks, labels."""

from __future__ import annotations

import itertools

import numpy as np

from emboalign_viz.app.panels.labels import ViewCamera, box_gap, label_size_px
from emboalign_viz.app.panels.layers import LAYERS, constraint_rgb
from emboalign_viz.app.server import ClientView


def _finished(make_app):
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    return app, app.view_for_server()


def _segments(xyz):
    return np.stack([xyz[:-1], xyz[1:]], axis=2).reshape(-1, 2, 3)


def test_by_default_the_selected_rollout_xi0_and_xi_star_are_shown_and_the_rest_on_request(make_app):
    app, view = _finished(make_app)
    sc = view.scene
    assert sc.layers.states() == {layer.key: layer.default for layer in LAYERS}
    assert sc.layers.states() == {"tracks": True, "marks": True, "xi0": True, "xi_opt": True, "iterates": False,
                                  "others": False, "cloud": True, "kp_labels": True}
    nodes = sc.node_visible()
    p = "/client-1"
    for name in (f"{p}/tracks", f"{p}/ee_path", f"{p}/violations", f"{p}/xi0/line", f"{p}/xi_opt/line",
                 f"{p}/labels/xi0", f"{p}/labels/xi_opt", f"{p}/labels/kp0"):
        assert nodes.get(name) is True, name
    assert f"{p}/other_tracks" not in nodes
    assert view.optimizer.line is None and view.optimizer.label is None  # iterates: off
    # The selected (accepted) rollout 2's tracks, each keypoint's path.
    tr2 = app.state.trial.outputs["depth"].get(2)
    np.testing.assert_allclose(sc.tracks.points, _segments(tr2.xyz), atol=1e-6)
    # Show the other rollouts: rollout 0 (the only other lifted one) appears, in grey.
    sc.layers.checkboxes["others"].value = True
    tr0 = app.state.trial.outputs["depth"].get(0)
    assert sc.others.visible
    np.testing.assert_allclose(sc.others.points, _segments(tr0.xyz), atol=1e-6)
    assert np.asarray(sc.others.colors).reshape(-1, 3).tolist()[0] == [150, 150, 150]
    # Selecting rollout 0 makes rollout 2 the other one.
    view.select_rollout(0)
    np.testing.assert_allclose(sc.others.points, _segments(tr2.xyz), atol=1e-6)
    np.testing.assert_allclose(sc.tracks.points, _segments(tr0.xyz), atol=1e-6)
    sc.layers.checkboxes["others"].value = False
    assert not sc.others.visible
    # Rollout 1 was never lifted: no tracks and no marks, and the legend says why.
    view.select_rollout(1)
    assert not sc.tracks.visible and not sc.ee_path.visible and not sc.marks.visible and not sc.now.visible
    assert "rollout 1 is not lifted" in sc.layers.legend.content and "not violated" not in sc.layers.legend.content


def test_violated_timesteps_are_marked_on_the_stand_in_path_in_the_constraints_colour(make_app):
    app, view = _finished(make_app)
    sc = view.scene
    # Rollout 2's cost has `above` violated at t = 4 and 5 (the decision table's timesteps).
    assert app.state.output("selection").cost(2).violations[0].timesteps == (4, 5)
    assert [(m.t, m.name) for m in sc.mark_list] == [(4, "above"), (5, "above")]
    ee = app.state.trial.outputs["depth"].get(2).xyz[:, 0]  # the program's grasp keypoint 0 stands in
    np.testing.assert_allclose(sc.marks.points, ee[4:6], atol=1e-6)
    assert [tuple(c) for c in np.asarray(sc.marks.colors)] == [constraint_rgb(0)] * 2 == [(0xd6, 0x27, 0x28)] * 2
    np.testing.assert_allclose(sc.ee_path.points, _segments(ee[:, None, :]), atol=1e-6)
    legend = sc.layers.legend.content
    assert '<span style="color:#d62728">●</span> `above` — **t = 4–5**' in legend
    assert "`bad` — not violated" in legend and "rollout 2's keypoints" in legend
    # At the marked frame the current-frame keypoints turn red, elsewhere they keep the tracks' cyan.
    view.time.set_frame(5)
    assert tuple(np.asarray(sc.now.colors)[0]) == (255, 30, 30)
    view.time.set_frame(3)
    assert tuple(np.asarray(sc.now.colors)[0]) == (0, 200, 255)
    # Marks are their own layer: hiding the tracks keeps them.
    sc.layers.set("tracks", False)
    assert not sc.tracks.visible and not sc.ee_path.visible and not sc.now.visible and sc.marks.visible
    sc.layers.set("marks", False)
    assert not sc.marks.visible
    assert "_(off)_" in sc.layers.legend.content


def test_layer_toggles_take_their_labels_with_them_and_labels_keep_apart(make_app):
    app, view = _finished(make_app)
    sc = view.scene
    assert {k for k in sc.labels.handles if k.startswith("kp")} == {"kp0", "kp1", "kp2", "kp3"}
    sc.layers.set("xi0", False)
    assert not sc.plan["xi0"]["line"].visible and "xi0" not in sc.labels.handles
    assert sc.labels.handles["xi_opt"].text == "xi*"
    sc.layers.set("kp_labels", False)
    assert not any(k.startswith("kp") for k in sc.labels.handles)
    sc.layers.set("xi0", True)
    sc.layers.set("kp_labels", True)
    view.optimizer.set_iteration(1)  # stepping the optimizer turns its layer on
    assert sc.layers.shown("iterates") and view.optimizer.show.value
    assert view.optimizer.label.text == "iterate 1"
    # Keypoints 0 and 1 are 2 cm apart, and xi0, xi* and the iterate end within 2 cm of each other:
    # through the view's camera no two label boxes come within 3 px.
    cam = ViewCamera.of(app.server)
    shown = [p for p in sc.labels.placed.values() if p.visible]
    assert len(shown) == 7
    px, _ = cam.project(np.array([p.position for p in shown]))
    boxes = [(x, y, x + label_size_px(p.text)[0], y + label_size_px(p.text)[1]) for p, (x, y) in zip(shown, px)]
    assert min(box_gap(a, b) for a, b in itertools.combinations(boxes, 2)) >= 3.0 - 1e-6
    # The Optimizer tab's checkbox and the Layers checkbox are one toggle.
    view.optimizer.show.value = False
    assert not sc.layers.shown("iterates") and not view.optimizer.line.visible and view.optimizer.label is None
    sc.layers.set("iterates", True)
    assert view.optimizer.show.value and view.optimizer.line.visible


def test_the_shared_point_cloud_toggle_follows_in_every_browser(make_app):
    app, a = _finished(make_app)
    b = ClientView(app, app.server, -2)
    assert app.shared.cloud.visible
    a.scene.layers.checkboxes["cloud"].value = False
    assert not app.shared.cloud.visible
    assert b.scene.layers.checkboxes["cloud"].value is False  # b's checkbox shows the shared state
    b.scene.layers.checkboxes["cloud"].value = True
    assert app.shared.cloud.visible and a.scene.layers.checkboxes["cloud"].value is True
    # The other layers stay each browser's own.
    b.scene.layers.set("xi_opt", False)
    assert a.scene.plan["xi_opt"]["line"].visible and not b.scene.plan["xi_opt"]["line"].visible
    names = app.server.scene._handle_from_node_name
    assert "/client-2/tracks" in names
    b.remove()
    assert "/client-2/tracks" not in names and "/client-2/labels/xi0" not in names
    a.scene.layers.checkboxes["cloud"].value = False  # b has left: nothing breaks
    assert not app.shared.cloud.visible and app.state.last_error is None
