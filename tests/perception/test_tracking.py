"""Tracking: the embedded LK tracker on a textured square with known motion."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.context import Cancelled, StageContext
from pipeline.tracking import LKConfig, LucasKanadeTracker
from pipeline.types import Rollout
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
