"""The 3D view's pure parts: label placement (no two labels closer than the gap on screen) and the
violation marks (which timesteps, in which constraint's colour)."""

from __future__ import annotations

import itertools

import numpy as np

from emboalign_viz.app.panels.labels import (LabelRequest, ViewCamera, box_gap, label_size_px, place_labels)
from emboalign_viz.app.panels.layers import (CONSTRAINT_PALETTE, constraint_rgb, legend_markdown, mark_points,
                                             violation_marks)
from pipeline.constraints.cost import scope_mask, spatial_cost
from pipeline.core import types as t

CAMERA = ViewCamera(position=np.array([0.8, 0.0, 0.5]), look_at=np.array([0.4, 0.0, 0.0]),
                    up=np.array([0.0, 0.0, 1.0]), fov=np.deg2rad(75.0), height_px=900)


def _screen_boxes(placed, camera):
    """Each shown label's box as the camera sees it, from its 3D position alone (re-projected)."""
    shown = [p for p in placed if p.visible]
    px, _ = camera.project(np.array([p.position for p in shown]).reshape(-1, 3))
    out = []
    for p, (x, y) in zip(shown, px):
        w, h = label_size_px(p.text)
        out.append((p.key, (x, y, x + w, y + h)))
    return out


def _crowd() -> list[LabelRequest]:
    """The collision of the issue: three trajectories ending at one point, 12 keypoints a few mm apart."""
    rng = np.random.default_rng(0)
    end = np.array([0.40, 0.02, 0.06])
    reqs = [LabelRequest("xi_opt", "xi*", tuple(end), 0.0), LabelRequest("xi0", "xi0", tuple(end + 0.002), 1.0),
            LabelRequest("iterate", "iterate 10", tuple(end - 0.001), 2.0)]
    for k in range(12):
        reqs.append(LabelRequest(f"kp{k}", str(k), tuple(end + rng.normal(0, 0.006, 3)), 10.0 + k))
    return reqs


def test_crowded_labels_are_placed_at_least_the_gap_apart_on_screen():
    reqs = _crowd()
    gap = 3.0
    placed = place_labels(reqs, CAMERA, gap_px=gap)
    assert [p.key for p in placed] == [r.key for r in reqs]  # request order
    assert all(p.visible for p in placed)  # four rings hold all 15
    boxes = _screen_boxes(placed, CAMERA)
    # Without placement every label would sit within a few pixels of the others.
    raw, _ = CAMERA.project(np.array([r.anchor for r in reqs]))
    assert np.max(np.linalg.norm(raw - raw[0], axis=1)) < 20.0
    for (ka, a), (kb, b) in itertools.combinations(boxes, 2):
        assert box_gap(a, b) >= gap - 1e-6, (ka, kb, box_gap(a, b))
    # The first label keeps its first spot; the ones pushed off it get a leader line to their anchor.
    assert not placed[0].moved and np.allclose(raw[0] + 3.0, _screen_boxes(placed[:1], CAMERA)[0][1][:2])
    assert sum(p.moved for p in placed) >= 12


def test_with_no_room_left_the_lower_priority_labels_are_hidden():
    reqs = _crowd()
    placed = place_labels(reqs, CAMERA, gap_px=3.0, rings=0)  # one spot each, all the same
    shown = [p.key for p in placed if p.visible]
    assert shown == ["xi_opt"]  # priority 0 wins; every other label would cover it
    far = LabelRequest("far", "far away", (0.4, 0.3, 0.0), 50.0)  # lowest priority, but nothing near it
    assert place_labels([*reqs, far], CAMERA, rings=0)[-1].visible


def test_labels_far_apart_stay_on_their_anchors_and_one_behind_the_camera_is_hidden():
    reqs = [LabelRequest("a", "a", (0.4, -0.2, 0.0)), LabelRequest("b", "b", (0.4, 0.2, 0.0)),
            LabelRequest("behind", "behind", (1.5, 0.0, 1.0))]
    a, b, behind = place_labels(reqs, CAMERA)
    assert not a.moved and not b.moved and a.visible and b.visible
    assert np.linalg.norm(a.position - a.anchor) < 0.005  # a few pixels up and right of the anchor
    assert not behind.visible


def test_placement_follows_the_camera_distance():
    reqs = [LabelRequest("a", "a", (0.40, 0.000, 0.0)), LabelRequest("b", "b", (0.40, 0.015, 0.0))]
    near = ViewCamera(np.array([0.6, 0.0, 0.2]), np.array([0.4, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]),
                      np.deg2rad(75.0), 900)
    far = ViewCamera(np.array([2.4, 0.0, 2.0]), np.array([0.4, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]),
                     np.deg2rad(75.0), 900)
    assert not any(p.moved for p in place_labels(reqs, near))  # 1.5 cm is ~30 px at 0.3 m: room for both
    moved = place_labels(reqs, far)
    assert moved[1].moved  # at 2.8 m the same 1.5 cm is ~5 px: b steps aside
    boxes = _screen_boxes(moved, far)
    assert box_gap(boxes[0][1], boxes[1][1]) >= 3.0 - 1e-6


def _program(specs) -> t.ConstraintProgram:
    return t.ConstraintProgram(source="", constraints=tuple(t.ConstraintSpec(n, "", s, 1) for n, s in specs),
                               num_stages=1, stage_bounds=(0.0, 1.0), grasp_keypoint=0, grasp_keypoints=(0,),
                               release_keypoints=(-1,), version=1, parent_version=None, origin="vlm", backend="test")


def test_violation_marks_are_the_scoped_positive_values_in_each_constraints_colour():
    prog = _program([("lift", "path"), ("on_top", "goal"), ("clear", "path")])
    T = 6
    values = np.full((T, 3), -0.01)
    values[[1, 2], 0] = [0.02, 0.001]  # lift: violated at 1 and 2
    values[3, 1] = 0.5  # on_top is a goal: t = 3 is out of its scope, so not a violation
    values[5, 1] = 0.03  # ... but its last timestep is
    values[2, 2] = 0.004  # clear: violated at 2, the same t as lift
    values[4, 2] = np.nan  # an evaluation error: shown as an error, not marked
    mask = scope_mask(prog, T)
    cost = spatial_cost(prog, values, mask, rollout=3)
    marks = violation_marks(cost, prog.names, mask)
    assert [(m.t, m.name) for m in marks] == [(1, "lift"), (2, "lift"), (2, "clear"), (5, "on_top")]
    assert [m.constraint for m in marks] == [0, 0, 2, 1]
    assert [m.rgb for m in marks] == [(0xd6, 0x27, 0x28), (0xd6, 0x27, 0x28), (0x94, 0x67, 0xbd), (0x2c, 0xa0, 0x2c)]
    assert constraint_rgb(len(CONSTRAINT_PALETTE)) == constraint_rgb(0)  # the palette repeats
    assert violation_marks(None, prog.names, mask) == ()
    # Without a mask: the cost's own violations, by name. Those of lift and on_top are the same
    # timesteps; Eq. 2 counts clear's NaN at t = 4 as its violation (and lists only that).
    no_mask = violation_marks(cost, prog.names)
    assert [(m.t, m.name) for m in no_mask] == [(1, "lift"), (2, "lift"), (4, "clear"), (5, "on_top")]
    # Another program version's constraint names: only the ones it still has are marked, in its colours.
    assert [(m.t, m.constraint) for m in violation_marks(cost, ("on_top",))] == [(5, 0)]

    # On the path, the second constraint violated at t = 2 is stacked above the first.
    path = np.stack([np.linspace(0, 0.5, T), np.zeros(T), np.full(T, 0.1)], axis=1)
    path[5] = np.nan  # no stand-in position at t = 5: that mark is left out
    pts, cols = mark_points(marks, path, spacing=0.01)
    np.testing.assert_allclose(pts, [path[1], path[2], path[2] + [0, 0, 0.01]], atol=1e-6)
    assert cols.tolist() == [list(m.rgb) for m in marks[:3]]

    legend = legend_markdown(prog.names, marks, 3, {"others": False})
    assert '<span style="color:#d62728">●</span> `lift` — **t = 1–2**' in legend
    assert '<span style="color:#2ca02c">●</span> `on_top` — **t = 5**' in legend
    assert '<span style="color:#9467bd">●</span> `clear` — **t = 2**' in legend
    assert "rollout 3's keypoints" in legend and "other lifted rollouts' tracks _(off)_" in legend
    assert legend.count("(off)") == 1
    unscored = legend_markdown(prog.names, (), 1, {}, lifted=False, scored=False)
    assert "rollout 1 is not lifted" in unscored and "_selection has not scored rollout 1_" in unscored
    assert "not violated" not in unscored and "`lift`" in unscored
