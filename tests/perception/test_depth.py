"""Depth: back-projection, the affine calibration against injected corruption, lifting."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.types import Rollout, Track2D
from pipeline.depth.embedded import EmbeddedDepth, EmbeddedDepthConfig
from pipeline.depth.lifting import backproject, fit_affine, lift, project, sample_depth
from tests.perception import _synth as S

T = 6


def _scene_depth() -> np.ndarray:
    """(T, H, W) metres: a table plane with a box that slides right; a strip of invalid depth."""
    cam = S.camera()
    plane = S.plane_depth(cam)
    out = np.repeat(plane[None], T, axis=0).copy()
    for t in range(T):
        out[t, 80:140, 60 + 4 * t : 130 + 4 * t] -= 0.12
    out[:, :6, :] = 0.0
    return out


def _rollout(index: int) -> Rollout:
    return Rollout(index=index, frames=np.zeros((T, S.H, S.W, 3), np.uint8), fps=8.0, backend="test")


def test_backproject_round_trips_projection():
    cam = S.camera()
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0.1, 0.5, 20), rng.uniform(-0.1, 0.2, 20), rng.uniform(0.0, 0.2, 20)])
    uv, z = project(xyz, cam)
    assert np.all(z > 0)
    np.testing.assert_allclose(backproject(uv, z, cam), xyz, atol=1e-9)


def test_backproject_checks_shapes():
    with pytest.raises(ValueError, match=r"uv should have shape \(K, 2\)"):
        backproject(np.zeros((3, 3)), np.zeros(3), S.camera())
    with pytest.raises(ValueError, match="z should have shape"):
        backproject(np.zeros((3, 2)), np.zeros(4), S.camera())


@pytest.mark.parametrize("index", [0, 1, 2, 5])
def test_fit_recovers_injected_affine(index):
    D = _scene_depth()
    backend = EmbeddedDepth(lambda i: D, EmbeddedDepthConfig(seed=3))
    d_hat = backend.estimate(_rollout(index), None)
    assert d_hat.shape == D.shape and d_hat.dtype == np.float32
    assert np.all(d_hat[D == 0] == 0), "invalid pixels stay invalid"
    a, b = backend.injected_affine(index)
    fit = fit_affine(d_hat[0], D[0])
    assert fit.space == "depth"
    assert fit.alpha == pytest.approx(a, rel=0.02)
    # beta in metres: within 2 % of the scene depth (noise in D_hat biases least squares a little).
    assert abs(fit.beta - b) <= 0.02 * float(np.median(D[0][D[0] > 0]))
    assert fit.residual_rmse < 0.02
    assert 0.5 < fit.inlier_fraction <= 1.0
    assert np.isnan(fit.residual_map[D[0] == 0]).all()


def test_embedded_depth_is_seeded_and_differs_per_rollout():
    D = _scene_depth()
    b1 = EmbeddedDepth(lambda i: D, EmbeddedDepthConfig(seed=1))
    b2 = EmbeddedDepth(lambda i: D, EmbeddedDepthConfig(seed=1))
    np.testing.assert_array_equal(b1.estimate(_rollout(4), None), b2.estimate(_rollout(4), None))
    assert b1.injected_affine(0) != b1.injected_affine(1)
    assert b1.name == "embedded:sim-depth+affine-corruption"


def test_embedded_depth_checks_rendered_shape():
    backend = EmbeddedDepth(lambda i: np.zeros((T, 10, 10), np.float32))
    with pytest.raises(ValueError, match="rendered depth of rollout 0 should have shape"):
        backend.estimate(_rollout(0), None)


def test_fit_is_robust_to_outliers():
    rng = np.random.default_rng(1)
    D = S.plane_depth(S.camera())
    d_hat = (D - 0.2) / 1.5
    bad = rng.random(D.shape) < 0.1
    d_obs = np.where(bad, D + rng.uniform(0.1, 0.5, D.shape), D)
    fit = fit_affine(d_hat, d_obs)
    assert fit.alpha == pytest.approx(1.5, rel=1e-3)
    assert fit.beta == pytest.approx(0.2, abs=1e-3)
    assert fit.inlier_fraction == pytest.approx(0.9, abs=0.02)
    naive = fit_affine(d_hat, d_obs, robust=False)
    assert abs(naive.beta - 0.2) > abs(fit.beta - 0.2)


def test_lift_of_point_on_plane_within_5mm():
    cam = S.camera()
    D = _scene_depth()
    backend = EmbeddedDepth(lambda i: D, EmbeddedDepthConfig(seed=7))
    d_hat = backend.estimate(_rollout(0), None)
    fit = fit_affine(d_hat[0], D[0])
    # Known table points (z = 0), away from the box, at subpixel positions.
    xyz_true = np.array([[0.25, -0.45, 0.0], [0.55, -0.6, 0.0], [0.35, -1.0, 0.0]])
    uv, _ = project(xyz_true, cam)
    assert np.all((uv > 10) & (uv < [S.W - 10, S.H - 10]))
    assert not np.any((uv[:, 1] > 75) & (uv[:, 1] < 145) & (uv[:, 0] > 55) & (uv[:, 0] < 160)), "off the box"
    uv_t = np.repeat(uv[None], T, axis=0)
    vis = np.ones((T, 3), bool)
    vis[3, 1] = False
    track = Track2D(rollout=0, uv=uv_t, visible=vis, fb_error=np.zeros((T, 3)), backend="test")
    t3 = lift(track, d_hat, fit, cam, backend=backend.name)
    assert t3.xyz.shape == (T, 3, 3) and t3.backend == backend.name
    assert not t3.valid[3, 1] and np.isnan(t3.xyz[3, 1]).all()
    err = np.linalg.norm(t3.xyz[t3.valid] - np.broadcast_to(xyz_true, (T, 3, 3))[t3.valid], axis=1)
    assert err.max() < 0.005


def test_sample_depth_outside_image_or_invalid_is_nan():
    D = np.ones((1, 20, 20), np.float32)
    D[0, :, :10] = 0
    uv = np.array([[[15.2, 10.7], [3.0, 3.0], [-5.0, 4.0], [np.nan, 1.0]]])
    z = sample_depth(D, uv)
    assert z[0, 0] == pytest.approx(1.0)
    assert np.isnan(z[0, 1:]).all()


def test_lift_checks_shapes():
    track = Track2D(rollout=0, uv=np.zeros((4, 2, 2)), visible=np.ones((4, 2), bool), fb_error=np.zeros((4, 2)), backend="t")
    fit = fit_affine(np.ones((5, 5)) + np.arange(5), np.ones((5, 5)) + np.arange(5))
    with pytest.raises(ValueError, match=r"depth_frames should have shape \(4, H, W\)"):
        lift(track, np.ones((3, 5, 5)), fit, S.camera())
