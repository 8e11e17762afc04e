"""Depth Anything V2 backend, the inverse-depth frame tie and calibration, and the external
video-depth command. The model is a tiny random DepthAnything built here and loaded back through
the same `from_pretrained(path, local_files_only=True)` call that real checkpoints use."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest

from pipeline.core.model_io import ExternalCommandError, WeightsMissing
from pipeline.core.types import Rollout
from pipeline.depth.calibration import (
    calibrate_inverse_depth,
    inverse_to_depth,
    inverse_video_to_depth,
    robust_line,
    tie_frames,
)
from pipeline.depth.command import ExternalDepthConfig, ExternalVideoDepth
from pipeline.depth.depth_anything import DepthAnythingConfig, DepthAnythingV2Depth, da_input_size

H, W = 48, 64


def scene_depth(T: int = 6) -> np.ndarray:
    """(T, H, W) metres: a tilted table plane 0.8..1.4 m with a box at 0.6 m sliding right."""
    v, u = np.mgrid[0:H, 0:W]
    table = 1.4 - 0.6 * v / (H - 1) + 0.05 * u / (W - 1)
    D = np.repeat(table[None], T, axis=0).astype(np.float64)
    for t in range(T):
        D[t, 10:20, 8 + 3 * t : 18 + 3 * t] = 0.6
    return D


def per_frame_inverse(D: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What a per-frame model outputs: s_t / D + c_t, with a different (s_t, c_t) each frame."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.5, 3.0, len(D))
    c = rng.uniform(0.05, 0.5, len(D))
    return s[:, None, None] / D + c[:, None, None], s, c


# ------------------------------------------------------------------------------------------------
# Frame tie and calibration (pure numpy)
# ------------------------------------------------------------------------------------------------


def test_tie_frames_recovers_known_affines_exactly() -> None:
    D = scene_depth()
    raw, s, c = per_frame_inverse(D)
    static = np.ones((H, W), bool)
    static[8:22, :] = False  # the band the box slides through
    tie = tie_frames(raw, static)
    a_true = s[0] / s
    b_true = c[0] - a_true * c
    np.testing.assert_allclose(tie.scale, a_true, rtol=0, atol=1e-6)
    np.testing.assert_allclose(tie.shift, b_true, rtol=0, atol=1e-6)
    # static pixels of every tied frame now equal frame 0's
    np.testing.assert_allclose(tie.inverse[:, static], np.broadcast_to(raw[0][static], (len(D), static.sum())), atol=1e-6)


def test_tie_frames_without_a_mask_trims_the_moving_box() -> None:
    D = scene_depth()
    raw, s, c = per_frame_inverse(D, seed=1)
    tie = tie_frames(raw, None)
    np.testing.assert_allclose(tie.scale, s[0] / s, atol=1e-6)
    assert (tie.inlier_fraction[1:] < 1.0).all()  # the box pixels were dropped


def test_tie_frames_is_robust_to_ten_percent_outliers() -> None:
    D = scene_depth(T=4)
    raw, s, c = per_frame_inverse(D, seed=2)
    rng = np.random.default_rng(3)
    noisy = raw * (1 + 1e-3 * rng.standard_normal(raw.shape))
    for t in range(len(D)):
        bad = rng.random((H, W)) < 0.10
        noisy[t][bad] = rng.uniform(0.1, 5.0, bad.sum())
    tie = tie_frames(noisy, np.ones((H, W), bool))
    np.testing.assert_allclose(tie.scale, s[0] / s, rtol=5e-3)
    np.testing.assert_allclose(tie.shift, c[0] - (s[0] / s) * c, atol=5e-3)
    assert (tie.inlier_fraction[1:] > 0.75).all()


def test_robust_line_is_exact_on_clean_points() -> None:
    x = np.linspace(0.1, 2.0, 500)
    y = 3.0 * x - 0.25
    y[::10] += 7.0
    a, b, inl = robust_line(x, y)
    assert abs(a - 3.0) < 1e-9 and abs(b + 0.25) < 1e-9
    assert inl.sum() == 450


def test_calibrate_inverse_depth_recovers_metric_depth() -> None:
    D = scene_depth(T=1)[0]
    raw = 2.2 / D + 0.3
    obs = D.copy()
    obs[0:5, :] = 0.0  # holes in the sensor depth
    fit = calibrate_inverse_depth(raw, obs)
    assert fit.space == "inverse-depth"
    assert abs(fit.alpha - 1 / 2.2) < 1e-9 and abs(fit.beta + 0.3 / 2.2) < 1e-9
    np.testing.assert_allclose(inverse_to_depth(raw, fit.alpha, fit.beta), D, rtol=1e-5)
    assert fit.residual_rmse < 1e-6 and np.isnan(fit.residual_map[0, 0])


def test_whole_video_to_metres_ties_then_calibrates() -> None:
    D = scene_depth()
    raw, _, _ = per_frame_inverse(D, seed=4)
    est = inverse_video_to_depth(raw, reference_depth=D[0].astype(np.float32))
    np.testing.assert_allclose(est.depth, D, rtol=1e-4)  # the moving box too, in every frame
    rel = inverse_video_to_depth(raw).depth
    assert abs(np.median(rel[0]) - 1.0) < 1e-6
    # relative depth is depth up to scale only when the model's shift is 0
    np.testing.assert_allclose(inverse_video_to_depth(2.0 / D).depth, D / np.median(D[0]), rtol=1e-4)


def test_inverse_to_depth_marks_invalid_pixels() -> None:
    inv = np.array([[1.0, 0.0, np.nan, 0.5]])
    np.testing.assert_array_equal(inverse_to_depth(inv, 1.0, -0.75), np.array([[4.0, 0.0, 0.0, 0.0]], np.float32))
    assert inverse_to_depth(np.array([[0.01]]), max_depth_m=50.0)[0, 0] == 0.0


def test_da_input_size_follows_the_reference_rule() -> None:
    assert da_input_size(240, 320) == (518, 686)
    assert da_input_size(480, 640) == (518, 686)
    h, w = da_input_size(37, 53, input_size=28)
    assert h % 14 == 0 and w % 14 == 0 and min(h, w) >= 28


# ------------------------------------------------------------------------------------------------
# The transformers model
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory, transformers) -> str:
    import torch

    torch.manual_seed(0)
    bb = transformers.Dinov2Config(
        image_size=56, patch_size=14, hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
        intermediate_size=64, out_indices=[1, 2, 3, 4], reshape_hidden_states=False,
    )
    cfg = transformers.DepthAnythingConfig(
        backbone_config=bb, patch_size=14, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 64],
        fusion_hidden_size=16, head_hidden_size=8,
    )
    path = tmp_path_factory.mktemp("da_tiny")
    transformers.DepthAnythingForDepthEstimation(cfg).eval().save_pretrained(path)
    return str(path)


def _rollout(T: int = 5) -> Rollout:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
    frames = np.stack([np.roll(base, t, axis=1) for t in range(T)])
    return Rollout(index=3, frames=frames, fps=10.0, backend="test")


def test_tiny_model_shapes_and_determinism(tiny_checkpoint: str) -> None:
    cfg = DepthAnythingConfig(checkpoint=tiny_checkpoint, device="cpu", input_size=42, batch_size=2)
    backend = DepthAnythingV2Depth(cfg)
    r = _rollout()
    raw = backend.predict(r.frames)
    assert raw.shape == (5, 30, 40) and raw.dtype == np.float32 and np.isfinite(raw).all()
    np.testing.assert_array_equal(raw, backend.predict(r.frames))
    np.testing.assert_array_equal(raw, DepthAnythingV2Depth(cfg).predict(r.frames))  # a fresh load
    assert backend.name == f"depth-anything-v2:{tiny_checkpoint}"
    rel = backend.estimate(r)
    assert rel.shape == (5, 30, 40) and rel.dtype == np.float32 and (rel >= 0).all()
    est = backend.estimate_detailed(r, reference_depth=np.full((30, 40), 0.9, np.float32))
    assert est.calibration is not None and est.tie is not None and est.tie.scale.shape == (5,)


def test_metric_flag_must_match_the_checkpoint(tiny_checkpoint: str) -> None:
    backend = DepthAnythingV2Depth(DepthAnythingConfig(checkpoint=tiny_checkpoint, device="cpu", metric=True))
    with pytest.raises(ValueError, match="relative model but the config says metric=True"):
        backend.load()


@pytest.mark.parametrize("checkpoint", ["depth-anything/Depth-Anything-V2-Small-hf", "/nonexistent/da-v2-small"])
def test_missing_weights_say_how_to_get_them(checkpoint: str, transformers) -> None:
    backend = DepthAnythingV2Depth(DepthAnythingConfig(checkpoint=checkpoint, device="cpu"))
    with pytest.raises(WeightsMissing) as err:
        backend.estimate(_rollout(2))
    msg = str(err.value)
    assert f"no weights for {checkpoint!r}" in msg and "hf download" in msg and "local_files_only" in msg


# ------------------------------------------------------------------------------------------------
# External video-depth command
# ------------------------------------------------------------------------------------------------

FAKE_TOOL = textwrap.dedent(
    """
    import argparse, os, sys
    import cv2, numpy as np
    p = argparse.ArgumentParser()
    p.add_argument("--input"); p.add_argument("--output"); p.add_argument("--mode", default="npy")
    a = p.parse_args()
    cap = cv2.VideoCapture(a.input); n = 0
    while cap.read()[0]:
        n += 1
    print(f"read {n} frames", flush=True)
    if a.mode == "fail":
        print("CUDA out of memory (pretend)", file=sys.stderr); sys.exit(3)
    if a.mode == "hang":
        import time; time.sleep(30)
    v, u = np.mgrid[0:24, 0:32]
    for t in range(n):
        d = 1.0 + 0.01 * t + 0.0 * u
        print(f"PROGRESS {(t + 1) / n:.2f} frame {t}", flush=True)
        if a.mode == "npy":
            np.save(os.path.join(a.output, f"frame_{t}.npy"), d.astype(np.float32))
        elif a.mode == "png":
            cv2.imwrite(os.path.join(a.output, f"{t:04d}.png"), (d * 1000).astype(np.uint16))
        elif a.mode == "inverse":
            vv = np.mgrid[0:48, 0:64][0]  # full size: inverse depth is not linear under resizing
            np.save(os.path.join(a.output, f"{t:04d}.npy"), (2.0 * (0.5 + 0.5 * vv / 47.0) + 0.25).astype(np.float32))
    if a.mode == "stack":
        np.save(os.path.join(a.output, "video_depth.npy"), np.stack([1.0 + 0.01 * t + 0.0 * u for t in range(n)]).astype(np.float32))
    """
)


@pytest.fixture()
def tool(tmp_path) -> str:
    path = tmp_path / "fake_depth_tool.py"
    path.write_text(FAKE_TOOL)
    return f"{sys.executable} {path} --input {{video}} --output {{out_dir}}"


def _scene_rollout(T: int = 12) -> Rollout:
    rng = np.random.default_rng(1)
    return Rollout(index=0, frames=rng.integers(0, 255, (T, 48, 64, 3), dtype=np.uint8), fps=8.0, backend="test")


@pytest.mark.parametrize("mode,scale", [("npy", 1.0), ("png", 0.001), ("stack", 1.0)])
def test_external_depth_reads_frames_resized_to_the_rollout(tool: str, mode: str, scale: float) -> None:
    seen: list[tuple[float, str]] = []
    from pipeline.core.context import StageContext

    backend = ExternalVideoDepth(ExternalDepthConfig(command=f"{tool} --mode {mode}", png_scale=scale, label="fake"))
    depth = backend.estimate(_scene_rollout(), StageContext(on_progress=lambda f, s: seen.append((f, s))))
    assert depth.shape == (12, 48, 64) and depth.dtype == np.float32
    expected = 1.0 + 0.01 * np.arange(12)  # frame_10 sorts after frame_9 (natural order)
    np.testing.assert_allclose(depth.mean(axis=(1, 2)), expected, atol=1e-6)
    assert backend.name == "external-depth:fake"
    if mode != "stack":
        assert any("frame 11" in s for _, s in seen) and max(f for f, _ in seen) >= 0.85


def test_external_inverse_depth_is_calibrated_on_frame_zero(tool: str) -> None:
    v = np.mgrid[0:48, 0:64][0]
    D = 1.0 / (0.5 + 0.5 * v / 47.0)  # the fake tool writes 2 / D + 0.25
    backend = ExternalVideoDepth(ExternalDepthConfig(command=f"{tool} --mode inverse", kind="inverse"))
    est = backend.estimate_detailed(_scene_rollout(4), reference_depth=D.astype(np.float32))
    assert est.calibration is not None and est.tie is None
    np.testing.assert_allclose(est.depth, np.broadcast_to(D, (4, 48, 64)), rtol=1e-5)


def test_external_depth_failure_carries_stderr(tool: str) -> None:
    backend = ExternalVideoDepth(ExternalDepthConfig(command=f"{tool} --mode fail"))
    with pytest.raises(ExternalCommandError, match="(?s)status 3.*CUDA out of memory"):
        backend.estimate(_scene_rollout(3))


def test_external_depth_times_out(tool: str) -> None:
    backend = ExternalVideoDepth(ExternalDepthConfig(command=f"{tool} --mode hang", timeout_s=1.5))
    with pytest.raises(ExternalCommandError, match="timed out after 1.5 s"):
        backend.estimate(_scene_rollout(3))


def test_external_depth_that_writes_nothing_is_an_error(tool: str) -> None:
    backend = ExternalVideoDepth(ExternalDepthConfig(command=f"{tool} --mode none"))
    with pytest.raises(ExternalCommandError, match="wrote no depth files"):
        backend.estimate(_scene_rollout(3))


def test_external_depth_template_fields_are_checked() -> None:
    with pytest.raises(ValueError, match=r"uses \{input\}"):
        ExternalVideoDepth(ExternalDepthConfig(command="run --input {input}"))
