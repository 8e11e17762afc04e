"""Real video depth backends: Depth Anything V2 per frame (transformers) and an external video-depth
command (RollingDepth, Video Depth Anything), with the inverse-depth calibration they need.

Depth Anything V2's relative checkpoints predict *inverse* depth up to an unknown affine map, and
that map differs from frame to frame (each frame is estimated alone). Fitting one depth-space affine
on frame 0 and applying it to every frame (what `pipeline.depth.lifting.fit_affine` does for a temporally
consistent model) would be wrong twice. So this backend

1. ties the frames together (`tie_frames`): each frame's inverse depth is mapped affinely onto
   frame 0's, fitted on static background pixels with outlier trimming (moving objects and
   the gripper are outliers, not signal);
2. calibrates frame 0 in inverse-depth space against the observation (`calibrate_inverse_depth`):
   a * inv_0 + b ~ 1 / D_obs on the valid pixels;
3. returns depth 1 / (a * inv_t + b) in metres for every frame (0 where invalid or non-positive).

Downstream `fit_affine` then finds alpha ~ 1, beta ~ 0. Metric checkpoints skip all of this.

Licences: Depth-Anything-V2-Small is Apache-2.0; Base and Large are CC BY-NC 4.0.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.model_io import (
    ExternalCommandError,
    WeightsMissing,
    format_command,
    require,
    resolve_device,
    resolve_dtype,
    run_command,
    weights_missing_message,
)
from pipeline.core.types import DepthFit, Rollout
from pipeline.core.video import encode_mp4

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------------------------
# Robust fitting in inverse-depth space
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameTie:
    """Every frame's inverse depth mapped onto frame 0's: inv_tied_t = scale_t * inv_t + shift_t."""

    inverse: np.ndarray  # (T, H, W) float32 tied inverse depth; 0 where the input was invalid
    scale: np.ndarray  # (T,) float64 a_t (1 at t = 0)
    shift: np.ndarray  # (T,) float64 b_t (0 at t = 0)
    inlier_fraction: np.ndarray  # (T,) float64 fraction of the usable static pixels kept by the fit
    rmse: np.ndarray  # (T,) float64 inverse-depth residual over the inliers (frame-0 units)


def robust_line(
    x: np.ndarray,
    y: np.ndarray,
    *,
    trim: float = 0.4,
    iterations: int = 20,
    threshold_sigma: float = 3.0,
    seed: int = 0,
) -> tuple[float, float, np.ndarray]:
    """Fit y ~ a x + b robustly: Theil-Sen start, least-trimmed-squares steps, a final 3-sigma refit.

    The start is the median slope over random point pairs (robust to about 29 % outliers); the
    concentration steps refit on the (1 - trim) fraction of smallest residuals until the set stops
    changing; the last refits keep every point within `threshold_sigma` standard deviations (first
    the robust 1.4826 * median absolute residual, then the inliers' RMS). Noise-free inliers are
    fitted exactly.

    Returns:
        a, b and the (n,) bool inlier mask of the final fit.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = x.size
    if n < 3:
        raise ValueError(f"robust_line: need at least 3 points, got {n}.")
    rng = np.random.default_rng(seed)
    m = min(20000, n * 4)
    i = rng.integers(0, n, m)
    j = rng.integers(0, n, m)
    dx = x[j] - x[i]
    ok = np.abs(dx) > 1e-12 * max(float(np.ptp(x)), 1e-300)
    a = float(np.median((y[j] - y[i])[ok] / dx[ok])) if ok.any() else 1.0
    b = float(np.median(y - a * x))
    keep_n = max(3, int(math.ceil((1.0 - trim) * n)))
    kept = None
    for _ in range(max(iterations, 1)):
        r = np.abs(a * x + b - y)
        idx = np.argpartition(r, keep_n - 1)[:keep_n] if keep_n < n else np.arange(n)
        new = np.zeros(n, dtype=bool)
        new[idx] = True
        a, b = _lstsq_line(x[new], y[new])
        if kept is not None and np.array_equal(new, kept):
            break
        kept = new
    floor = 1e-9 * max(float(np.median(np.abs(y))), 1e-300)
    r = np.abs(a * x + b - y)
    sigma = 1.4826 * float(np.median(r))  # MAD of all residuals: robust while outliers < 50 %
    inl = r <= max(threshold_sigma * sigma, floor)
    for _ in range(2):
        if inl.sum() < 3:
            break
        a, b = _lstsq_line(x[inl], y[inl])
        r = np.abs(a * x + b - y)
        sigma = float(np.sqrt(np.mean(r[inl] ** 2)))
        new = r <= max(threshold_sigma * sigma, floor)
        if np.array_equal(new, inl):
            break
        inl = new
    return a, b, inl


def _lstsq_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Closed-form least squares of y ~ a x + b (centred for conditioning)."""
    mx, my = x.mean(), y.mean()
    dx = x - mx
    var = float(np.dot(dx, dx))
    a = float(np.dot(dx, y - my) / var) if var > 0 else 1.0
    return a, float(my - a * mx)


def _usable_inverse(inv: np.ndarray) -> np.ndarray:
    """Inverse depth is positive; 0 marks pixels a model clipped (too far) or that are unknown."""
    return np.isfinite(inv) & (inv > 0)


def tie_frames(
    inv: np.ndarray,
    static_mask: np.ndarray | None = None,
    *,
    trim: float = 0.4,
    min_pixels: int = 50,
    max_pixels: int = 20000,
) -> FrameTie:
    """Map every frame's relative inverse depth onto frame 0's with its own affine a_t, b_t.

    a_t * inv_t + b_t ~ inv_0 is fitted by `robust_line` on the pixels that are static (where
    `static_mask` is true, in frame t and frame 0) and usable (finite, > 0) in both frames. The
    moving object occupies different pixels in the two frames; the trimming drops them.

    Args:
        inv: (T, H, W) relative inverse depth, one unknown affine map per frame.
        static_mask: (H, W) or (T, H, W) bool, true on background that does not move; None = every
            pixel (then the trimming alone must reject what moves).
        trim: fraction of the largest residuals ignored by the trimmed least-squares steps.
        min_pixels: fewer usable static pixels than this raise ValueError.
        max_pixels: at most this many (an evenly strided subsample) enter each frame's fit.

    Returns:
        FrameTie with the tied (T, H, W) inverse depth and the per-frame affines.
    """
    inv = np.asarray(inv, dtype=np.float64)
    if inv.ndim != 3:
        raise ValueError(f"tie_frames: inv should have shape (T, H, W), got {inv.shape}.")
    T, H, W = inv.shape
    if static_mask is None:
        masks = np.ones((1, H, W), dtype=bool)
    else:
        masks = np.asarray(static_mask, dtype=bool)
        if masks.shape == (H, W):
            masks = masks[None]
        elif masks.shape != (T, H, W):
            raise ValueError(f"tie_frames: static_mask should have shape ({H}, {W}) or ({T}, {H}, {W}), got {masks.shape}.")
    usable = _usable_inverse(inv)
    base = usable[0] & masks[0]
    scale = np.ones(T)
    shift = np.zeros(T)
    frac = np.ones(T)
    rmse = np.zeros(T)
    out = np.zeros((T, H, W), dtype=np.float32)
    out[0] = np.where(usable[0], inv[0], 0.0)
    for t in range(1, T):
        sel = base & usable[t] & masks[t if len(masks) == T else 0]
        if sel.sum() < min_pixels:
            raise ValueError(
                f"tie_frames: frame {t} shares only {int(sel.sum())} usable static pixels with frame 0; "
                f"need {min_pixels} (is the static mask empty, or does the camera move?)."
            )
        x, y = inv[t][sel], inv[0][sel]
        if x.size > max_pixels:  # an evenly strided subsample: the fit needs thousands, not a frame's worth
            k = -(-x.size // max_pixels)
            x, y = x[::k], y[::k]
        a, b, inl = robust_line(x, y, trim=trim, seed=t)
        scale[t], shift[t] = a, b
        frac[t] = float(inl.mean())
        rmse[t] = float(np.sqrt(np.mean((a * x[inl] + b - y[inl]) ** 2)))
        out[t] = np.where(usable[t], a * inv[t] + b, 0.0)
    return FrameTie(inverse=out, scale=scale, shift=shift, inlier_fraction=frac, rmse=rmse)


def calibrate_inverse_depth(
    inv0: np.ndarray,
    obs_depth_m: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    trim: float = 0.4,
) -> DepthFit:
    """Fit a * inv0 + b ~ 1 / D_obs (inverse-depth space) on the valid pixels of the observation.

    Args:
        inv0: (H, W) relative inverse depth of frame 0 (tied frames share its affine).
        obs_depth_m: (H, W) observation depth, metres; 0 or non-finite = invalid.
        valid: optional (H, W) bool mask of the pixels allowed in the fit.

    Returns:
        DepthFit with alpha = a, beta = b, space "inverse-depth"; the residual map and RMSE are
        |1 / (a * inv0 + b) - D_obs| in metres (nan where a pixel was not used).
    """
    inv0 = np.asarray(inv0, dtype=np.float64)
    d = np.asarray(obs_depth_m, dtype=np.float64)
    if inv0.ndim != 2:
        raise ValueError(f"calibrate_inverse_depth: inv0 should have shape (H, W), got {inv0.shape}.")
    if d.shape != inv0.shape:
        raise ValueError(f"calibrate_inverse_depth: obs_depth_m should have shape {inv0.shape}, got {d.shape}.")
    usable = _usable_inverse(inv0) & np.isfinite(d) & (d > 0)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != inv0.shape:
            raise ValueError(f"calibrate_inverse_depth: valid should have shape {inv0.shape}, got {valid.shape}.")
        usable &= valid
    if usable.sum() < 3:
        raise ValueError(
            f"calibrate_inverse_depth: only {int(usable.sum())} pixels have valid depth in both maps; need at "
            "least 3 (check that the observation depth and the rollout's first frame overlap)."
        )
    x = inv0[usable]
    y = 1.0 / d[usable]
    a, b, inl = robust_line(x, y, trim=trim)
    den = a * x + b
    with np.errstate(divide="ignore", invalid="ignore"):
        res = np.where(den > 0, np.abs(1.0 / den - d[usable]), np.nan)
    residual_map = np.full(inv0.shape, np.nan, dtype=np.float32)
    residual_map[usable] = res.astype(np.float32)
    good = inl & np.isfinite(res)
    return DepthFit(
        alpha=float(a),
        beta=float(b),
        residual_rmse=float(np.sqrt(np.mean(res[good] ** 2))) if good.any() else float("nan"),
        inlier_fraction=float(inl.mean()),
        residual_map=residual_map,
        space="inverse-depth",
    )


def inverse_to_depth(inv: np.ndarray, a: float = 1.0, b: float = 0.0, max_depth_m: float = np.inf) -> np.ndarray:
    """1 / (a * inv + b) as float32; 0 where inv is unusable, the denominator <= 0 or depth > max."""
    inv = np.asarray(inv, dtype=np.float64)
    den = a * inv + b
    ok = _usable_inverse(inv) & (den > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(ok, 1.0 / np.where(ok, den, 1.0), 0.0)
    depth[depth > max_depth_m] = 0.0
    return depth.astype(np.float32)


def _relative_from_inverse(inv: np.ndarray) -> np.ndarray:
    """Tied inverse depth -> relative depth 1 / inv, scaled so frame 0's median is 1 (zero shift assumed)."""
    u = _usable_inverse(inv[0])
    med = float(np.median(inv[0][u])) if u.any() else 1.0
    return inverse_to_depth(inv / med)


# ----------------------------------------------------------------------------------------------
# Depth Anything V2 through transformers
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthAnythingConfig:
    """Depth Anything V2 per frame. A checkpoint is a hub id (found in the local cache) or a folder."""

    checkpoint: str = "depth-anything/Depth-Anything-V2-Small-hf"  # Apache-2.0; Base/Large are CC BY-NC
    metric: bool = False  # True for the Metric-{Indoor,Outdoor}-* checkpoints: output is metres already
    local_files_only: bool = True  # this tool never downloads unless told to
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:1" ...
    dtype: str = "float32"  # "float32" | "float16" | "bfloat16"
    batch_size: int = 8  # frames per forward pass
    input_size: int = 518  # short side of the network input (rounded up to a multiple of 14)
    max_depth_m: float = 50.0  # calibrated depth beyond this is marked invalid (0)
    trim: float = 0.4  # fraction ignored by the trimmed least-squares steps of the tie and calibration


def da_input_size(height: int, width: int, input_size: int = 518, multiple: int = 14) -> tuple[int, int]:
    """The network input size for a frame: short side >= input_size, aspect kept, multiples of 14.

    Follows the Depth Anything V2 reference transform (`keep_aspect_ratio`, `lower_bound`,
    `ensure_multiple_of=14`): scale so the short side is `input_size`, round each side to the
    nearest multiple, and round up instead where that would fall below the target.
    """
    s = input_size / min(height, width)

    def fit(x: float) -> int:
        y = int(round(x / multiple) * multiple)
        return y if y >= input_size else int(math.ceil(x / multiple) * multiple)

    return fit(height * s), fit(width * s)


class DepthAnythingV2Depth:
    """`VideoDepth` with Depth Anything V2 run on every frame (transformers, preprocessing in torch).

    Relative checkpoints: the frames are tied in inverse-depth space and, given the observation's
    depth, calibrated to metres (see the module docstring). Metric checkpoints: the model's metres.
    """

    def __init__(self, config: DepthAnythingConfig = DepthAnythingConfig(), model: Any | None = None) -> None:
        """
        Args:
            config: checkpoint, device, dtype, batching.
            model: an already built `DepthAnythingForDepthEstimation` (else loaded on first use).
        """
        if config.batch_size < 1:
            raise ValueError(f"DepthAnythingConfig.batch_size should be >= 1, got {config.batch_size}.")
        if config.input_size < 14:
            raise ValueError(f"DepthAnythingConfig.input_size should be >= 14, got {config.input_size}.")
        self.config = config
        self._model = model
        self.name = f"depth-anything-v2:{config.checkpoint}" + (":metric" if config.metric else "")

    def load(self) -> Any:
        """Load (once) and return the model, on the configured device and dtype, in eval mode."""
        if self._model is None:
            transformers = require("transformers", "Depth Anything V2")
            cfg = self.config
            # A folder that exists but fails to load is a real error, not missing weights.
            missing = (OSError,) if os.path.isdir(cfg.checkpoint) else (OSError, ValueError)
            try:
                model = transformers.AutoModelForDepthEstimation.from_pretrained(
                    cfg.checkpoint, local_files_only=cfg.local_files_only, dtype=resolve_dtype(cfg.dtype)
                )
            except missing as e:
                raise WeightsMissing(
                    weights_missing_message(
                        "Depth Anything V2", cfg.checkpoint, cfg.local_files_only,
                        f"hf download {cfg.checkpoint} --local-dir models/{cfg.checkpoint.split('/')[-1]}", e,
                    )
                ) from e
            self._model = model
        model = self._model
        kind = getattr(model.config, "depth_estimation_type", "relative")
        if (kind == "metric") != self.config.metric:
            raise ValueError(
                f"Depth Anything V2: checkpoint {self.config.checkpoint!r} is a {kind} model but the config says "
                f"metric={self.config.metric}; set DepthAnythingConfig(metric={kind == 'metric'})."
            )
        return model.to(resolve_device(self.config.device)).eval()

    def predict(self, frames: np.ndarray, ctx: StageContext | None = None) -> np.ndarray:
        """(T, H, W, 3) uint8 RGB -> (T, H, W) float32 raw model output at the frame size.

        Relative checkpoints give relative inverse depth (larger = nearer), metric ones metres.
        """
        torch = require("torch", "Depth Anything V2")
        F = torch.nn.functional
        ctx = ctx or StageContext()
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"frames should be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}.")
        model = self.load()
        param = next(model.parameters())
        T, H, W = frames.shape[:3]
        h, w = da_input_size(H, W, self.config.input_size)
        mean = torch.tensor(IMAGENET_MEAN, device=param.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=param.device).view(1, 3, 1, 1)
        out = np.empty((T, H, W), dtype=np.float32)
        bs = self.config.batch_size
        with torch.inference_mode():
            for s in range(0, T, bs):
                ctx.check()
                x = torch.from_numpy(np.ascontiguousarray(frames[s : s + bs])).to(param.device)
                x = x.permute(0, 3, 1, 2).float() / 255.0
                x = F.interpolate(x, size=(h, w), mode="bicubic", align_corners=False, antialias=(h < H or w < W))
                x = ((x.clamp(0.0, 1.0) - mean) / std).to(param.dtype)
                pred = model(pixel_values=x).predicted_depth  # (B, h, w)
                pred = F.interpolate(pred[:, None].float(), size=(H, W), mode="bilinear", align_corners=False)[:, 0]
                out[s : s + len(pred)] = pred.cpu().numpy()
                ctx.progress(min(s + bs, T) / T, f"depth frame {min(s + bs, T)}/{T}")
        return out

    def estimate(
        self,
        rollout: Rollout,
        ctx: StageContext | None = None,
        reference_depth: np.ndarray | None = None,
        static_mask: np.ndarray | None = None,
    ) -> np.ndarray:
        """(T, H, W) float32 depth of `rollout`; 0 where unknown.

        Args:
            rollout: the video.
            ctx: progress and cancellation.
            reference_depth: (H, W) observation depth in metres; with it a relative checkpoint's
                output is calibrated to metres, without it the result is frame-tied relative depth
                (1 / inverse depth, frame 0's median = 1, a zero inverse-depth shift assumed).
            static_mask: (H, W) or (T, H, W) bool background that does not move (used to tie the
                frames); None = every pixel, the trimming rejects what moves.
        """
        return self.estimate_detailed(rollout, ctx, reference_depth, static_mask).depth

    def estimate_detailed(
        self,
        rollout: Rollout,
        ctx: StageContext | None = None,
        reference_depth: np.ndarray | None = None,
        static_mask: np.ndarray | None = None,
    ) -> "DepthEstimate":
        """Like `estimate`, with the raw output, the frame tie and the calibration for the debugger."""
        ctx = ctx or StageContext()
        raw = self.predict(rollout.frames, ctx.sub(0.0, 0.9))
        if self.config.metric:
            depth = np.where(np.isfinite(raw) & (raw > 0), raw, 0.0).astype(np.float32)
            return DepthEstimate(depth=depth, raw=raw, tie=None, calibration=None, backend=self.name)
        cfg = self.config
        return inverse_video_to_depth(
            raw, reference_depth, static_mask, tie=True, trim=cfg.trim, max_depth_m=cfg.max_depth_m, backend=self.name
        )


@dataclass(frozen=True)
class DepthEstimate:
    """A depth backend's result with what the debugger shows about how it was made."""

    depth: np.ndarray  # (T, H, W) float32: metres when calibrated (or metric), else relative; 0 = unknown
    raw: np.ndarray  # (T, H, W) float32 the model's own output (inverse depth for relative models)
    tie: FrameTie | None  # per-frame affines onto frame 0, when the frames were tied
    calibration: DepthFit | None  # frame 0 against the observation (space "inverse-depth"), when given
    backend: str


def inverse_video_to_depth(
    raw: np.ndarray,
    reference_depth: np.ndarray | None = None,
    static_mask: np.ndarray | None = None,
    *,
    tie: bool = True,
    trim: float = 0.4,
    max_depth_m: float = 50.0,
    backend: str = "",
) -> DepthEstimate:
    """Relative inverse depth of a video -> depth: tie the frames, calibrate frame 0, invert.

    Args:
        raw: (T, H, W) relative inverse depth (larger = nearer; 0 = unknown).
        reference_depth: (H, W) observation depth in metres; None gives relative depth
            (1 / tied inverse depth, frame 0's median = 1).
        static_mask: (H, W) or (T, H, W) background used by `tie_frames`.
        tie: fit one affine per frame onto frame 0 (per-frame models); False when the model is
            temporally consistent (video depth models), so frame 0's calibration holds for all.
        trim: outlier fraction for the robust fits.
        max_depth_m: calibrated depth beyond this is marked 0.
        backend: the name recorded in the result.
    """
    raw = np.asarray(raw, dtype=np.float32)
    if raw.ndim != 3:
        raise ValueError(f"inverse_video_to_depth: raw should have shape (T, H, W), got {raw.shape}.")
    T, H, W = raw.shape
    tied = tie_frames(raw, static_mask, trim=trim) if tie and T > 1 else None
    inv = tied.inverse if tied is not None else np.where(_usable_inverse(raw), raw, 0.0).astype(np.float32)
    if reference_depth is None:
        return DepthEstimate(depth=_relative_from_inverse(inv), raw=raw, tie=tied, calibration=None, backend=backend)
    ref = np.asarray(reference_depth)
    if ref.shape != (H, W):
        raise ValueError(f"reference_depth should have shape ({H}, {W}) like the frames, got {ref.shape}.")
    fit = calibrate_inverse_depth(inv[0], ref, trim=trim)
    depth = inverse_to_depth(inv, fit.alpha, fit.beta, max_depth_m)
    return DepthEstimate(depth=depth, raw=raw, tie=tied, calibration=fit, backend=backend)


# ----------------------------------------------------------------------------------------------
# External video-depth command (RollingDepth, Video Depth Anything, ...)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExternalDepthConfig:
    """A video-depth model run as a command; it must write per-frame depth files into {out_dir}.

    The template may use {video} (an mp4 of the rollout), {frames_dir} (its frames as PNGs
    00000.png ...), {out_dir} (an empty folder) and {index} (the rollout index). Examples:
    `python run.py --input_video {video} --output_dir {out_dir} --encoder vits --save_npz` (Video
    Depth Anything, kind "inverse") or `python run_video.py -i {video} -o {out_dir} -p fast
    --save-npy true` (RollingDepth, kind "depth"), each run from its own checkout (`cwd`).
    """

    command: str
    kind: str = "depth"  # "depth" (larger = farther) or "inverse" (disparity, larger = nearer)
    label: str = "external"  # shown in the backend name: "external-depth:<label>"
    timeout_s: float = 3600.0
    png_scale: float = 1.0  # a 16-bit PNG value times this is the depth (0.001 for millimetres)
    cwd: str | None = None  # working directory of the command (its checkout)
    max_depth_m: float = 50.0
    trim: float = 0.4


_DEPTH_SUFFIXES = (".npy", ".npz", ".png")


class ExternalVideoDepth:
    """`VideoDepth` through an external command, one run per rollout, read back from files.

    Video depth models are temporally consistent, so frames are not re-tied: with kind "inverse"
    and a reference depth, one inverse-depth affine fitted on frame 0 calibrates every frame.
    """

    def __init__(self, config: ExternalDepthConfig) -> None:
        if config.kind not in ("depth", "inverse"):
            raise ValueError(f"ExternalDepthConfig.kind should be 'depth' or 'inverse', got {config.kind!r}.")
        if config.timeout_s <= 0:
            raise ValueError(f"ExternalDepthConfig.timeout_s should be > 0, got {config.timeout_s}.")
        format_command(config.command, {k: "x" for k in ("video", "frames_dir", "out_dir", "index")})
        self.config = config
        self.name = f"external-depth:{config.label}"

    def estimate(
        self,
        rollout: Rollout,
        ctx: StageContext | None = None,
        reference_depth: np.ndarray | None = None,
        static_mask: np.ndarray | None = None,
    ) -> np.ndarray:
        """(T, H, W) float32 depth; calibrated metres for kind "inverse" with `reference_depth`.

        `static_mask` is accepted for the same call as `DepthAnythingV2Depth` and not used.
        """
        return self.estimate_detailed(rollout, ctx, reference_depth).depth

    def estimate_detailed(
        self, rollout: Rollout, ctx: StageContext | None = None, reference_depth: np.ndarray | None = None
    ) -> DepthEstimate:
        ctx = ctx or StageContext()
        frames = np.asarray(rollout.frames)
        T, H, W = frames.shape[:3]
        cfg = self.config
        with tempfile.TemporaryDirectory(prefix="emboalign-depth-") as tmp:
            video = os.path.join(tmp, f"rollout_{rollout.index:03d}.mp4")
            with open(video, "wb") as f:
                f.write(rollout.video_mp4 or encode_mp4(frames, rollout.fps or 10.0))
            frames_dir = os.path.join(tmp, "frames")
            out_dir = os.path.join(tmp, "out")
            os.makedirs(out_dir)
            if "{frames_dir}" in cfg.command:
                os.makedirs(frames_dir)
                for t, fr in enumerate(frames):
                    cv2.imwrite(os.path.join(frames_dir, f"{t:05d}.png"), cv2.cvtColor(fr, cv2.COLOR_RGB2BGR))
            argv = format_command(
                cfg.command, {"video": video, "frames_dir": frames_dir, "out_dir": out_dir, "index": str(rollout.index)}
            )
            run_command(argv, timeout_s=cfg.timeout_s, ctx=ctx.sub(0.0, 0.9), cwd=cfg.cwd, label=self.name)
            raw = read_depth_files(out_dir, (H, W), png_scale=cfg.png_scale, label=self.name)
        if raw.shape[0] != T:
            raw = raw[np.rint(np.linspace(0, raw.shape[0] - 1, T)).astype(int)]
        if cfg.kind == "depth":
            depth = np.where(np.isfinite(raw) & (raw > 0), raw, 0.0).astype(np.float32)
            return DepthEstimate(depth=depth, raw=raw, tie=None, calibration=None, backend=self.name)
        return inverse_video_to_depth(
            raw, reference_depth, tie=False, trim=cfg.trim, max_depth_m=cfg.max_depth_m, backend=self.name
        )


def _natural_key(p: Path) -> list[Any]:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", str(p))]


def read_depth_files(out_dir: str, size_hw: tuple[int, int], *, png_scale: float = 1.0, label: str = "depth") -> np.ndarray:
    """Read what a video-depth command wrote: (T, H, W) float32 resized to `size_hw`.

    Accepted, searched recursively: one .npy / .npz holding a (T, h, w) stack, or one 2D file per
    frame (.npy, or 16-bit single-channel .png times `png_scale`), in natural sort order. When both
    .npy and .png frames exist the .npy are used (tools often write coloured previews as PNG).
    """
    H, W = size_hw
    root = Path(out_dir)
    files = {s: sorted((p for p in root.rglob(f"*{s}") if p.is_file()), key=_natural_key) for s in _DEPTH_SUFFIXES}
    arrays: list[np.ndarray] = []
    loaded = {p: _load_array(p) for p in files[".npy"] + files[".npz"]}
    stacks = [p for p, a in loaded.items() if a.ndim == 3]
    if stacks:
        if len(stacks) > 1:
            raise ExternalCommandError(f"{label}: found {len(stacks)} (T, H, W) stacks in the output ({stacks[0].name}, ...); expected one.")
        arrays = list(loaded[stacks[0]])
    elif files[".npy"]:
        arrays = [loaded[p] for p in files[".npy"]]
    elif files[".png"]:
        for p in files[".png"]:
            a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if a is None or a.ndim != 2 or a.dtype != np.uint16:
                what = "unreadable" if a is None else f"{a.dtype} with shape {a.shape}"
                raise ExternalCommandError(
                    f"{label}: {p.name} is {what}; depth PNGs must be 16-bit single-channel (or write .npy)."
                )
            arrays.append(a.astype(np.float32) * png_scale)
    if not arrays:
        listing = ", ".join(sorted(p.name for p in root.rglob("*"))[:10]) or "nothing"
        raise ExternalCommandError(f"{label}: the command wrote no depth files (.npy, .npz, 16-bit .png) to its output folder; found: {listing}.")
    out = np.empty((len(arrays), H, W), dtype=np.float32)
    for t, a in enumerate(arrays):
        a = np.asarray(a, dtype=np.float32)
        if a.ndim != 2:
            raise ExternalCommandError(f"{label}: frame {t} has shape {a.shape}; expected a 2D depth map.")
        out[t] = a if a.shape == (H, W) else cv2.resize(a, (W, H), interpolation=cv2.INTER_LINEAR)
    return out


def _load_array(p: Path) -> np.ndarray:
    if p.suffix == ".npz":
        with np.load(p) as z:
            keys = list(z.keys())
            if len(keys) != 1:
                raise ExternalCommandError(f"{p.name} holds {len(keys)} arrays ({', '.join(keys[:5])}); expected one.")
            return np.asarray(z[keys[0]])
    return np.load(p, allow_pickle=False)
