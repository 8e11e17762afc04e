"""Tracking: the embedded LK tracker on a textured square with known motion."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.context import Cancelled, StageContext
from pipeline.core.types import Rollout
from pipeline.tracking.embedded import LKConfig, LucasKanadeTracker
from tests.perception import _synth as S

T = 48


def _video(present=None):
    bg = S.Texture(11)
    sq = S.Shape("square", (90.0, 100.0), 26.0, 4)
    path = S.smooth_path(T, velocity=(1.7, 0.6), accel=(0.02, -0.01))
    frames = S.render(bg, [sq], [path], present=None if present is None else [present])
    return Rollout(index=3, frames=frames, fps=8.0, backend="test"), path


QUERY = np.array([[80.0, 90.0], [100.0, 95.0], [90.0, 110.0], [75.5, 104.2], [104.0, 88.0]])


def test_tracks_known_motion_within_half_pixel():
    rollout, path = _video()
    tr = LucasKanadeTracker().track(rollout, QUERY, StageContext())
    assert tr.backend == "embedded:opencv-lk" and tr.rollout == 3
    assert tr.uv.shape == (T, 5, 2) and tr.visible.shape == (T, 5) and tr.fb_error.shape == (T, 5)
    assert tr.visible.all()
    truth = QUERY[None] + path[:, None, :]
    err = np.linalg.norm(tr.uv - truth, axis=2)
    assert err.max() < 0.5, err.max()
    assert np.all(tr.fb_error[0] == 0)
    assert np.nanmax(tr.fb_error) < 0.2


def test_points_of_a_disappearing_object_are_lost_and_stay_lost():
    present = np.ones(T, bool)
    present[20:] = False
    rollout, path = _video(present)
    tr = LucasKanadeTracker().track(rollout, QUERY, None)
    assert tr.visible[:20].all()
    assert not tr.visible[20:].any()
    assert np.isnan(tr.fb_error[21:]).all()
    # Lost points keep their last tracked position (finite).
    np.testing.assert_allclose(tr.uv[-1], tr.uv[19])


def test_query_outside_image_is_invisible_from_the_start():
    rollout, _ = _video()
    tr = LucasKanadeTracker().track(rollout, np.array([[-3.0, 10.0], [90.0, 100.0]]), None)
    assert not tr.visible[:, 0].any() and tr.visible[:, 1].all()


def test_input_checks_name_the_field():
    rollout, _ = _video()
    with pytest.raises(ValueError, match=r"query_uv should have shape \(K, 2\)"):
        LucasKanadeTracker().track(rollout, np.zeros((3,)), None)
    with pytest.raises(ValueError, match="LKConfig.win"):
        LucasKanadeTracker(LKConfig(win=20))


def test_cancel_stops_tracking():
    rollout, _ = _video()
    ctx = StageContext()
    ctx.cancel_event.set()
    with pytest.raises(Cancelled):
        LucasKanadeTracker().track(rollout, QUERY, ctx)


@pytest.mark.xfail(reason="re-detection not yet confirmed on this synthetic texture (WIP, see report)", strict=False)
def test_object_that_jumps_out_of_lk_range_is_redetected_by_appearance():
    # A teleport-like jump of 45 px at frame 20: LK loses the points, the frame-0 appearance of the
    # instance (support mask) finds it again and LK from frame 0 confirms each point.
    bg = S.Texture(11)
    sq = S.Shape("square", (90.0, 100.0), 26.0, 4)
    path = S.smooth_path(T, velocity=(0.8, 0.3))
    path[20:] += np.array([45.0, 20.0])
    frames = S.render(bg, [sq], [path])
    mask = np.zeros(frames.shape[1:3], np.int32)
    mask[76:125, 66:115] = 1
    # (colour check off: this synthetic texture's colour changes within a pixel, see LKConfig.chroma_tol)
    tr = LucasKanadeTracker(LKConfig(chroma_tol=None)).track(
        Rollout(index=0, frames=frames, fps=8.0, backend="test"), QUERY, None, support_mask=mask)
    assert tr.visible[:20].all()
    assert tr.visible[22:].all(axis=0).sum() >= 4
    truth = QUERY[None] + path[:, None, :]
    err = np.linalg.norm(tr.uv - truth, axis=2)
    assert err[:20].max() < 1.0
    # At least four of the five are re-found where they are (LK itself may keep one on a false match).
    good = [(tr.visible[22:, k] & (err[22:, k] < 1.0)).all() for k in range(QUERY.shape[0])]
    assert sum(good) >= 4, err[22:].max(axis=0)


def test_colour_check_rejects_a_grey_pixel_on_a_coloured_point():
    from pipeline.tracking.embedded import _colour_matches, _neighbourhood_chroma

    f0 = np.zeros((20, 20, 3), np.uint8)
    f0[:] = (210, 180, 30)  # yellow
    ref = _neighbourhood_chroma(f0, np.array([[10.0, 10.0], [5.0, 5.0]]))
    f1 = f0.copy()
    f1[10, 10] = (120, 120, 125)  # a grey occluder over the first point
    f1[5, 5] = (105, 90, 15)  # the second point in shadow: same chromaticity
    ok = _colour_matches(f1, np.array([[10.0, 10.0], [5.0, 5.0]]), ref, 0.07)
    assert ok.tolist() == [False, True]
