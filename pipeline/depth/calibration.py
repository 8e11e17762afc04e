"""Calibrating relative inverse depth: tie the frames of a video together, then fit frame 0 to the
observation, in inverse-depth space.

Relative depth models (Depth Anything V2's relative checkpoints, Video Depth Anything) predict
*inverse* depth up to an unknown affine map, and a per-frame model's map differs from frame to frame
(each frame is estimated alone). Fitting one depth-space affine on frame 0 and applying it to every
frame (what `pipeline.depth.lifting.fit_affine` does for a temporally consistent model) would be wrong
twice. So

1. `tie_frames` maps each frame's inverse depth affinely onto frame 0's, fitted on static background
   pixels with outlier trimming (moving objects and the gripper are outliers, not signal);
2. `calibrate_inverse_depth` fits frame 0 against the observation: a * inv_0 + b ~ 1 / D_obs on the
   valid pixels;
3. `inverse_to_depth` returns depth 1 / (a * inv_t + b) in metres (0 where invalid or non-positive).

Downstream `fit_affine` then finds alpha ~ 1, beta ~ 0. `inverse_video_to_depth` runs the three steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.core.types import DepthFit
from pipeline.depth.lifting import lstsq_line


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
        a, b = lstsq_line(x[new], y[new])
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
        a, b = lstsq_line(x[inl], y[inl])
        r = np.abs(a * x + b - y)
        sigma = float(np.sqrt(np.mean(r[inl] ** 2)))
        new = r <= max(threshold_sigma * sigma, floor)
        if np.array_equal(new, inl):
            break
        inl = new
    return a, b, inl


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
