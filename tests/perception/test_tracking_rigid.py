"""The embedded rigid-support tracker: keypoints carried by their object's fitted motion.

A textured square on a textured background, its motion known exactly; the observation gives its
depth (a fronto-parallel plane) and its instance mask, as the tabletop's observation does.
"""

from __future__ import annotations

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Observation, Rollout
from pipeline.tracking import BACKENDS
from pipeline.tracking.embedded import LucasKanadeTracker
from pipeline.tracking.rigid import RigidSupportTracker
from tests.perception import _synth as S

T = 40
CENTRE = (150.0, 120.0)
HALF = 22.0
QUERY = np.array([[140.0, 110.0], [160.0, 112.0], [150.0, 130.0], [135.5, 127.2], [163.0, 104.0]])


def _observation(frame0: np.ndarray) -> Observation:
    mask = np.zeros((S.H, S.W), np.int32)
    c = np.rint(CENTRE).astype(int)
    h = int(HALF)
    mask[c[1] - h:c[1] + h + 1, c[0] - h:c[0] + h + 1] = 1
    depth = np.full((S.H, S.W), 1.0, np.float32)
    depth[mask == 1] = 0.8
    return Observation(rgb=frame0, depth=depth, camera=S.camera(), instruction="", instance_masks=mask,
                       instance_names={1: "square"}, backend="test:synthetic")


def _frames(path: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
    sq = S.Shape("square", CENTRE, HALF, 4)
    return S.render(S.Texture(11), [sq], [path], None if scales is None else [scales])


def _track(frames: np.ndarray, tracker=None):
    rollout = Rollout(index=2, frames=frames, fps=8.0, backend="test")
    tracker = tracker or RigidSupportTracker()
    obs = _observation(frames[0])
    return tracker.track(rollout, QUERY, StageContext(), support_mask=obs.instance_masks, observation=obs)


def test_is_the_embedded_backend_and_says_what_it_is():
    assert BACKENDS["embedded"] == "pipeline.tracking.rigid:RigidSupportTracker"
    assert RigidSupportTracker.name == "embedded:opencv-lk+rigid-support-pnp+dense-check"


def test_a_session_tracked_before_the_dense_check_keeps_its_tracker():
    from pipeline.core.config import PipelineConfig
    from pipeline.graph import Trial
    from pipeline.graph.backends import restore_former_embedded
    from pipeline.tracking import FORMER_TRACKER_NAME

    with Trial(PipelineConfig(task="stack", seed=0)) as trial:
        assert trial.backends.tracker.name == RigidSupportTracker.name
        assert restore_former_embedded(trial, {"tracking": FORMER_TRACKER_NAME}) == ["tracking"]
        old = trial.backends.tracker
    assert old.name == FORMER_TRACKER_NAME == "embedded:opencv-lk+rigid-support-pnp"
    assert old.rigid.photometric is None and not old.rigid.report_motion
    path = S.smooth_path(T, velocity=(1.6, 0.7))
    tr = _track(_frames(path), old)
    assert tr.backend == FORMER_TRACKER_NAME and tr.support_motion is None and tr.support_uv is not None
    new = _track(_frames(path))
    assert new.support_motion is not None and new.support_motion.shape == (T, 1, 4, 4)


def test_keypoints_follow_known_motion_and_carry_support_tracks():
    path = S.smooth_path(T, velocity=(1.6, 0.7), accel=(0.03, -0.02))
    tr = _track(_frames(path))
    truth = QUERY[None] + path[:, None, :]
    err = np.linalg.norm(tr.uv - truth, axis=2)
    assert tr.visible.all()
    assert err.max() < 1.0 and np.median(err) < 0.1, (err.max(), np.median(err))
    S_ = tr.support_uv.shape[1]
    assert S_ >= 20 and tr.support_uv.shape == (T, S_, 2) and tr.support_visible.shape == (T, S_)
    assert set(np.unique(tr.support_instance)) == {1}
    sup_truth = tr.support_uv[0][None].astype(np.float64) + path[:, None, :]
    sup_err = np.linalg.norm(tr.support_uv - sup_truth, axis=2)[tr.support_visible]
    assert np.percentile(sup_err, 95) < 0.5


def test_a_grey_occluder_hides_keypoints_that_are_still_placed_by_their_object():
    path = S.smooth_path(T, velocity=(1.2, 0.4))
    frames = _frames(path).copy()
    # A grey bar (the gripper) slides down over the left part of the square in frames 12..27.
    covered = np.zeros((T, len(QUERY)), bool)  # at least 2 px inside the bar
    clear = np.ones((T, len(QUERY)), bool)  # at least 2 px outside it
    for t in range(12, 28):
        x0 = int(round(path[t, 0] + CENTRE[0] - HALF - 2))
        y1 = int(round(path[t, 1] + CENTRE[1] - HALF + 3 * (t - 11)))
        frames[t, :max(y1, 0), x0:x0 + 20] = (128, 128, 132)
        u, v = QUERY[:, 0] + path[t, 0], QUERY[:, 1] + path[t, 1]
        covered[t] = (u >= x0 + 2) & (u < x0 + 18) & (v < y1 - 2)
        clear[t] = (u < x0 - 2) | (u >= x0 + 22) | (v >= y1 + 2)
    assert covered.sum() >= 10 and clear[12:28].sum() >= 40
    tr = _track(frames)
    truth = QUERY[None] + path[:, None, :]
    err = np.linalg.norm(tr.uv - truth, axis=2)
    assert not tr.visible[covered].any(), "a keypoint under the grey bar is not seen"
    assert tr.visible[clear].mean() > 0.95
    assert err[clear].max() < 1.0, err[clear].max()
    assert err[covered].max() < 3.0, err[covered].max()  # placed by its object while covered


def test_a_deformation_still_shows_in_the_tracks():
    # The square stretches by 50 % along x (the deformation defect): no rigid motion explains that, so
    # the keypoints keep their own tracks and the stretch shows.
    path = np.zeros((T, 2))
    sx = np.linspace(1.0, 1.5, T)
    scales = np.stack([sx, np.ones(T)], axis=1)
    tr = _track(_frames(path, scales))
    a, b = 3, 4  # the left- and right-most queries
    width0 = tr.uv[0, b, 0] - tr.uv[0, a, 0]
    width = tr.uv[-1, b, 0] - tr.uv[-1, a, 0]
    truth = (QUERY[b, 0] - CENTRE[0]) * 1.5 - (QUERY[a, 0] - CENTRE[0]) * 1.5
    assert width / width0 > 1.35, (width0, width, truth)


def test_a_jump_the_pixels_show_shows_in_the_tracks():
    # A teleport: the square jumps 40 px at frame 20. The tracks must jump too (not be smoothed over).
    path = S.smooth_path(T, velocity=(0.8, 0.3))
    path[20:] += np.array([40.0, 18.0])
    tr = _track(_frames(path))
    truth = QUERY[None] + path[:, None, :]
    err = np.linalg.norm(tr.uv - truth, axis=2)
    assert err[:20].max() < 0.5
    jump = np.linalg.norm(tr.uv[25] - tr.uv[18], axis=1)
    true_jump = np.linalg.norm(truth[25] - truth[18], axis=1)
    # Re-found where it is (the appearance search, then the fit), or lost; never smoothed over.
    refound = tr.visible[25] & (np.abs(jump - true_jump) < 2.0)
    assert (refound | ~tr.visible[25]).all() and refound.sum() >= 4
    assert np.median(err[22:]) < 0.5 and np.percentile(err[22:], 95) < 2.5


def test_without_an_observation_it_is_the_lk_tracker():
    path = S.smooth_path(T, velocity=(1.6, 0.7))
    frames = _frames(path)
    rollout = Rollout(index=0, frames=frames, fps=8.0, backend="test")
    tracker = RigidSupportTracker()
    tr = tracker.track(rollout, QUERY, None)
    lk = LucasKanadeTracker(tracker.config).track(rollout, QUERY, None)
    assert tr.backend == RigidSupportTracker.name and tr.support_uv is None and tr.support_instance is None
    np.testing.assert_array_equal(tr.uv, lk.uv)
    np.testing.assert_array_equal(tr.visible, lk.visible)
