"""Diagnostics: first-frame consistency and camera motion on synthetic videos."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.core.types import Rollout
from pipeline.plausibility.diagnostics import diagnose
from tests.perception import _synth as S

T = 24


def _obs_and_video(camera_shift=None, seed_bg=21):
    bg = S.Texture(seed_bg)
    sq = S.Shape("square", (150.0, 120.0), 24.0, 3)
    path = S.smooth_path(T, velocity=(2.5, 0.0))
    frames = S.render(bg, [sq], [path], camera_shift=camera_shift, T=T)
    obs = S.tabletop_observation()
    masks = np.zeros((S.H, S.W), np.int32)
    masks[96:144, 126:174] = 1
    obs = dataclasses.replace(obs, rgb=S.render(bg, [sq], [np.zeros((1, 2))], T=1)[0], instance_masks=masks, instance_names={1: "box"})
    return obs, Rollout(index=2, frames=frames, fps=8.0, backend="test")


def test_static_camera_gives_no_motion_and_small_first_frame_error():
    obs, rollout = _obs_and_video()
    d = diagnose(rollout, obs)
    assert d.rollout == 2 and d.camera_motion_px.shape == (T,)
    assert d.camera_motion_max_px < 0.2
    assert d.first_frame_error < 0.01


def test_global_translation_is_measured_within_1px():
    shift = np.stack([np.linspace(0, 9.0, T), np.linspace(0, -4.0, T)], 1)
    obs, rollout = _obs_and_video(camera_shift=shift)
    d = diagnose(rollout, obs)
    truth = np.linalg.norm(shift, axis=1)
    assert np.abs(d.camera_motion_px - truth).max() < 1.0
    assert d.camera_motion_max_px == pytest.approx(truth.max(), abs=1.0)


def test_a_different_first_frame_has_a_larger_error():
    obs, rollout = _obs_and_video()
    _, other = _obs_and_video(seed_bg=99)
    same = diagnose(rollout, obs).first_frame_error
    diff = diagnose(other, obs).first_frame_error
    assert diff > 5 * same and diff > 0.05


def test_checks_frames():
    obs, rollout = _obs_and_video()
    bad = dataclasses.replace(rollout, frames=rollout.frames.astype(np.float32))
    with pytest.raises(ValueError, match="rollout.frames should be"):
        diagnose(bad, obs)
