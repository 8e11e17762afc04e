"""The keypoints panel and the keypoint edits: new versions, depth-lifted xyz, stale downstream, crowding."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from emboalign_viz.app.restore import trial_from_session
from pipeline.core.config import PipelineConfig
from pipeline.core.types import STAGES
from pipeline.depth.lifting import backproject
from pipeline.graph.trial import Trial
from pipeline.keypoints import edits as ke
from tests.app.synthetic_trial import SyntheticTrial

DOWNSTREAM = ("constraints", "tracking", "depth", "selection", "grasp", "retarget", "optimize", "execute")


def click(button) -> None:
    button.value = True


@pytest.fixture(scope="module")
def real_obs_kp():
    """The embedded tabletop's observation and proposed keypoints (stack, seed 0)."""
    from pipeline.sim import make_world  # heavy: pipeline.sim loads open3d

    cfg = PipelineConfig(n_rollouts=6, n_frames=24)
    with Trial(cfg, world=make_world(cfg.task, cfg.seed, cfg.width, cfg.height)) as trial:
        assert trial.run_stage("observation").state == "done"
        assert trial.run_stage("keypoints").state == "done"
        yield trial.outputs["observation"], trial.outputs["keypoints"]


def _interior_pixel(obs, iid: int, not_near: np.ndarray | None = None) -> tuple[float, float]:
    """A pixel deep inside mask iid (its depth is the object's, not an edge's)."""
    m = (obs.instance_masks == iid).astype(np.uint8)
    dist = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    if not_near is not None:
        vv, uu = np.mgrid[0:m.shape[0], 0:m.shape[1]]
        for u, v in not_near:
            dist[np.hypot(uu - u, vv - v) < 6] = 0
    v, u = np.unravel_index(np.argmax(dist), dist.shape)
    return float(u), float(v)


def _pixel_xyz(obs, u: float, v: float) -> np.ndarray:
    return backproject(np.array([[u, v]]), np.array([obs.depth[int(v), int(u)]], dtype=np.float64), obs.camera)[0]


def test_move_relifts_from_depth_and_takes_the_object_under_the_pixel(real_obs_kp):
    obs, kp = real_obs_kp
    other = next(i for i in obs.instance_names if i != int(kp.instance_ids[0]) and (obs.instance_masks == i).any())
    u, v = _interior_pixel(obs, other)
    moved = ke.move_keypoint(obs, kp, 0, u, v)
    assert moved.count == kp.count
    assert np.allclose(moved.uv[0], (u, v))
    assert int(moved.instance_ids[0]) == other and moved.object_names[0] == obs.instance_names[other]
    assert np.linalg.norm(moved.xyz[0] - _pixel_xyz(obs, u, v)) < 0.005  # within 5 mm of the back-projection
    assert np.array_equal(moved.xyz[1:], kp.xyz[1:]) and moved.backend == ke.EDIT_BACKEND
    assert not np.array_equal(moved.annotated_rgb, kp.annotated_rgb)  # label 0 redrawn at its new place


def test_add_delete_swap_reorder(real_obs_kp):
    obs, kp = real_obs_kp
    iid = int(kp.instance_ids[-1])
    u, v = _interior_pixel(obs, iid, not_near=kp.uv)
    added = ke.add_keypoint(obs, kp, u, v)
    assert added.count == kp.count + 1 and int(added.instance_ids[-1]) == iid and added.kinds[-1] == "user"
    assert np.linalg.norm(added.xyz[-1] - _pixel_xyz(obs, u, v)) < 0.005
    assert np.array_equal(added.uv[:-1], kp.uv)  # existing numbers keep their meaning
    deleted = ke.delete_keypoint(obs, kp, 1)
    assert deleted.count == kp.count - 1
    assert np.array_equal(deleted.uv, np.delete(kp.uv, 1, axis=0))
    swapped = ke.swap_keypoints(obs, kp, 0, 2)
    assert np.array_equal(swapped.uv[[0, 2]], kp.uv[[2, 0]]) and np.array_equal(swapped.xyz[[0, 2]], kp.xyz[[2, 0]])
    assert swapped.object_names[0] == kp.object_names[2]
    order = list(range(kp.count))[::-1]
    rev = ke.reorder_keypoints(obs, kp, order)
    assert np.array_equal(rev.uv, kp.uv[::-1])
    assert np.array_equal(ke.renumber_left_to_right(obs, rev).uv, ke.renumber_left_to_right(obs, kp).uv)
    assert ke.parse_order(", ".join(map(str, order)), kp.count) == order
    with pytest.raises(ke.KeypointEditError, match="exactly once"):
        ke.parse_order("0, 0", kp.count)
    with pytest.raises(ke.KeypointEditError, match="not on an object mask"):
        ke.add_keypoint(obs, kp, 1.0, 1.0)  # the image corner is table / background
    with pytest.raises(ke.KeypointEditError, match="outside"):
        ke.move_keypoint(obs, kp, 0, -5.0, 3.0)
    with pytest.raises(ke.KeypointEditError, match="index"):
        ke.delete_keypoint(obs, kp, kp.count)


def test_crowded_pairs_are_recomputed(real_obs_kp):
    obs, kp = real_obs_kp
    spread = kp
    while spread.crowded:  # first pull every crowded pair apart by deleting one of each
        spread = ke.delete_keypoint(obs, spread, spread.crowded[0][1])
    assert spread.crowded == ()
    u, v = spread.uv[0]
    crowded = ke.add_keypoint(obs, spread, u + 1.0, v) if obs.instance_masks[int(v), int(u + 1)] else \
        ke.add_keypoint(obs, spread, u, v)
    assert (0, crowded.count - 1) in crowded.crowded


def test_panel_edits_are_new_versions_and_make_downstream_stale(make_app):
    app = make_app()
    view = app.view_for_server()
    state = app.state
    click(view.stages.all_button)
    assert state.wait_idle(30)
    panel = view.keypoints
    assert panel.image.visible and "crowded label pair" in panel.crowded.content and "**0–1**" in panel.crowded.content
    assert panel.image.image.shape[:2] == (2 * 48, 2 * 64)
    v0 = state.trial.outputs["keypoints"].version
    panel.pick.value = panel.pick.options[3]  # keypoint 2 (options start with "–")
    assert panel._selected == 2 and panel.u.value == pytest.approx(33.0)
    panel.u.value, panel.v.value = 15.0, 15.0  # inside the green block's mask
    click(panel.move_button)
    assert state.wait_idle(10)
    kp = state.trial.outputs["keypoints"]
    assert kp.version == v0 + 1 and np.allclose(kp.uv[2], (15, 15))
    assert kp.object_names[2] == "green_block"
    obs = state.trial.outputs["observation"]
    z = ke.depth_on_mask(obs, 15, 15, 1)
    assert np.allclose(kp.xyz[2], backproject(np.array([[15.0, 15.0]]), np.array([z]), obs.camera)[0])
    assert all(state.trial.state(s) == "stale" for s in DOWNSTREAM)
    assert state.trial.state("keypoints") == "done" and state.trial.state("rollouts") == "done"
    assert "| Constraints | ⚠ stale" in view.stages.table.content
    assert "stale after the edit" in panel.header.content and f"version **{kp.version}**" in panel.header.content
    # Add, delete, swap and renumber: one new version each, all stored in the session.
    panel.u.value, panel.v.value = 35.0, 30.0
    click(panel.add_button)
    assert state.wait_idle(10)
    panel.select(0)
    click(panel.delete_button)
    assert state.wait_idle(10)
    panel.select(0)
    panel.swap_with.value = 1
    click(panel.swap_button)
    assert state.wait_idle(10)
    panel.order.value = "3, 2, 1, 0"
    click(panel.order_button)
    assert state.wait_idle(10)
    kp = state.trial.outputs["keypoints"]
    assert kp.version == v0 + 5 and kp.count == 4
    done = [r for r in state.session.records("keypoints") if r.state == "done"]
    assert len(done) == 6 and all(r.backend == "user" for r in done[1:])
    assert len(re.findall(r"^\| v\d+", panel.versions.content, flags=re.M)) == 6
    assert f"| v{done[-1].version} ← current" in panel.versions.content
    assert state.session.load_output("keypoints").version == kp.version
    assert np.array_equal(state.session.load_output("keypoints", done[1].version).uv[2], (15, 15))
    # Reopened, the session comes back with the edited keypoints current.
    reopened = trial_from_session(state.session)
    assert reopened.outputs["keypoints"].version == kp.version
    # "Next step" runs the stale stages again.
    click(view.stages.all_button)
    assert state.wait_idle(30)
    assert all(state.trial.state(s) in ("done", "reused") for s in STAGES)


def test_bad_edit_says_why_and_makes_no_version(make_app):
    app = make_app()
    view = app.view_for_server()
    state = app.state
    panel = view.keypoints
    assert "not run yet" in panel.header.content and panel.move_button.disabled
    state.submit("stage", "keypoints")
    assert state.wait_idle(10)
    assert not panel.move_button.disabled
    v0 = state.trial.outputs["keypoints"].version
    panel.u.value, panel.v.value = 2.0, 2.0  # background
    click(panel.add_button)
    assert state.wait_idle(10)
    assert "not on an object mask" in panel.message.content
    click(panel.move_button)  # nothing picked
    assert "pick the keypoint" in panel.message.content
    panel.order.value = "0, 1"
    click(panel.order_button)
    assert "exactly once" in panel.message.content
    assert state.trial.outputs["keypoints"].version == v0


def test_edit_waits_for_a_running_stage(make_app):
    trial = SyntheticTrial(slow_stage="rollouts")
    app = make_app(trial)
    view = app.view_for_server()
    state = app.state
    state.submit("stage", "keypoints")
    assert state.wait_idle(10)
    state.submit("stage", "rollouts")
    assert trial.started.wait(10)
    view.keypoints.select(0)
    view.keypoints.u.value, view.keypoints.v.value = 15.0, 15.0
    click(view.keypoints.move_button)
    assert "busy" in view.keypoints.message.content
    trial.release.set()
    assert state.wait_idle(10)
    click(view.keypoints.move_button)
    assert state.wait_idle(10)
    assert np.allclose(state.trial.outputs["keypoints"].uv[0], (15, 15))


def test_pick_in_the_3d_view_sets_the_pixel_then_moves_the_keypoint(make_app):
    """The image on the camera's image plane in the scene: a click ray there picks u, v."""
    app = make_app()
    view = app.view_for_server()
    state = app.state
    click(view.stages.all_button)
    assert state.wait_idle(30)
    panel = view.keypoints
    assert panel._pick_handle is None
    panel.pick_3d.value = True
    handle = panel._pick_handle
    assert handle is not None and handle.name.endswith("/keypoint_pick")
    obs = state.trial.outputs["observation"]
    cam = obs.camera
    # A click seen from the observing camera through pixel (15, 15) (inside the green block's mask).
    ray = cam.T_world_cam[:3, :3] @ (np.linalg.inv(cam.K) @ np.array([15.0, 15.0, 1.0]))
    assert panel.pick_at(cam.T_world_cam[:3, 3], ray) == pytest.approx((15.0, 15.0), abs=1e-6)
    assert (panel.u.value, panel.v.value) == (15.0, 15.0) and "picked pixel **(15.0, 15.0)**" in panel.message.content
    # A ray that misses the image changes nothing.
    assert panel.pick_at(cam.T_world_cam[:3, 3], -ray) is None and panel.u.value == 15.0
    panel.select(2)
    panel.pick_at(cam.T_world_cam[:3, 3], ray)
    v0 = state.trial.outputs["keypoints"].version
    click(panel.move_button)
    assert state.wait_idle(10)
    kp = state.trial.outputs["keypoints"]
    assert kp.version == v0 + 1 and np.allclose(kp.uv[2], (15, 15)) and kp.object_names[2] == "green_block"
    panel.pick_3d.value = False
    assert panel._pick_handle is None
