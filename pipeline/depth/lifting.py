"""Lifting: the affine calibration (alpha, beta), back-projection and sampling of depth.

Paper Sec. III-B, "Spatial constraint satisfaction", steps (ii)-(iv): a monocular video depth model
gives relative depth maps D_hat_t; an affine map alpha * D_hat_1 + beta ~ D is fitted on the valid
pixels of the observation depth; the calibrated maps D_t = alpha * D_hat_t + beta lift the 2D tracks
into world coordinates with the known camera.

The backends that give D_hat_t are beside this file: `embedded.py` (the simulator's depth, degraded),
`depth_anything.py`, `command.py` (an external command) and `files.py`.
"""

from __future__ import annotations

import warnings

import numpy as np

from pipeline.core.types import Camera, DepthFit, Track2D, Track3D

# ----------------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------------


def backproject(uv: np.ndarray, z: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels and their depth (along the optical axis) to world points.

    Args:
        uv: (K, 2) pixel coordinates (u = column, v = row).
        z: (K,) depth in metres along the camera z axis; nan gives nan.
        camera: the pinhole camera (OpenCV convention).

    Returns:
        (K, 3) float64 world coordinates.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"backproject: uv should have shape (K, 2), got {uv.shape}.")
    if z.shape != (uv.shape[0],):
        raise ValueError(f"backproject: z should have shape ({uv.shape[0]},), got {z.shape}.")
    K = np.asarray(camera.K, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * (uv[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    p_cam = np.stack([x * z, y * z, z], axis=1)
    T = np.asarray(camera.T_world_cam, dtype=np.float64)
    return p_cam @ T[:3, :3].T + T[:3, 3]


def project(xyz: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """World points to pixels.

    Args:
        xyz: (K, 3) world coordinates.
        camera: the pinhole camera.

    Returns:
        uv (K, 2) float64 pixels and z (K,) float64 depth along the optical axis.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"project: xyz should have shape (K, 3), got {xyz.shape}.")
    T_cam_world = np.linalg.inv(np.asarray(camera.T_world_cam, dtype=np.float64))
    p_cam = xyz @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        h = p_cam @ np.asarray(camera.K, dtype=np.float64).T
        uv = h[:, :2] / h[:, 2:3]
    return uv, z


def sample_depth(depth: np.ndarray, uv: np.ndarray, window: int = 5, rel_tol: float = 0.02) -> np.ndarray:
    """Robust depth at subpixel positions of one or many frames.

    The value is the median of the valid (> 0, finite) pixels in a `window` x `window` box around
    the nearest pixel; where the four bilinear neighbours are all valid and within `rel_tol` of that
    median (a smooth surface, no depth edge) the bilinear value is used instead, for subpixel
    accuracy. Positions with no valid pixel in the box, or outside the image, give nan.

    Args:
        depth: (T, H, W) depth maps; 0 or non-finite = invalid.
        uv: (T, K, 2) pixel positions, one set per frame.

    Returns:
        (T, K) float64 depth.
    """
    depth = np.asarray(depth)
    uv = np.asarray(uv, dtype=np.float64)
    if depth.ndim != 3:
        raise ValueError(f"sample_depth: depth should have shape (T, H, W), got {depth.shape}.")
    T, H, W = depth.shape
    if uv.shape[:1] != (T,) or uv.ndim != 3 or uv.shape[2] != 2:
        raise ValueError(f"sample_depth: uv should have shape ({T}, K, 2), got {uv.shape}.")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"sample_depth: window should be odd and >= 1, got {window}.")
    Kn = uv.shape[1]
    finite = np.isfinite(uv).all(axis=2)
    u = np.where(finite, uv[..., 0], -1e9)
    v = np.where(finite, uv[..., 1], -1e9)
    inside = finite & (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)
    ui = np.clip(np.rint(u), 0, W - 1).astype(np.int64)
    vi = np.clip(np.rint(v), 0, H - 1).astype(np.int64)
    r = window // 2
    offs = np.arange(-r, r + 1)
    vv = np.clip(vi[..., None, None] + offs[:, None], 0, H - 1)  # (T, K, w, 1)
    uu = np.clip(ui[..., None, None] + offs[None, :], 0, W - 1)  # (T, K, 1, w)
    tt = np.arange(T)[:, None, None, None]
    patch = depth[tt, vv, uu].astype(np.float64).reshape(T, Kn, -1)
    patch = np.where(np.isfinite(patch) & (patch > 0), patch, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-nan windows give nan, as intended
        med = np.nanmedian(patch, axis=2) if patch.size else np.zeros((T, Kn))
    # Bilinear refinement on smooth surfaces.
    u0 = np.clip(np.floor(u), 0, W - 2).astype(np.int64)
    v0 = np.clip(np.floor(v), 0, H - 2).astype(np.int64)
    fu = np.clip(u - u0, 0.0, 1.0)
    fv = np.clip(v - v0, 0.0, 1.0)
    t2 = np.arange(T)[:, None]
    d00 = depth[t2, v0, u0].astype(np.float64)
    d01 = depth[t2, v0, u0 + 1].astype(np.float64)
    d10 = depth[t2, v0 + 1, u0].astype(np.float64)
    d11 = depth[t2, v0 + 1, u0 + 1].astype(np.float64)
    corners = np.stack([d00, d01, d10, d11], axis=-1)
    with np.errstate(invalid="ignore"):
        smooth = (np.isfinite(corners) & (corners > 0)).all(axis=-1)
        smooth &= (np.abs(corners - med[..., None]) <= rel_tol * np.abs(med[..., None])).all(axis=-1)
    bil = (d00 * (1 - fu) + d01 * fu) * (1 - fv) + (d10 * (1 - fu) + d11 * fu) * fv
    out = np.where(smooth, bil, med)
    return np.where(inside, out, np.nan)


# ----------------------------------------------------------------------------------------------
# Affine calibration
# ----------------------------------------------------------------------------------------------


def fit_affine(
    d_hat_1: np.ndarray,
    d_obs: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    robust: bool = True,
    iterations: int = 6,
    threshold_sigma: float = 3.0,
) -> DepthFit:
    """Fit alpha * D_hat_1 + beta ~ D (least squares in depth space).

    Pixels are used where both maps are finite and > 0 (and `valid`, if given). With `robust`, a few
    rounds of trimming refit on the pixels whose residual is within `threshold_sigma` robust
    standard deviations (1.4826 * MAD) of the median residual, so depth-edge blur and outliers do not bias the fit.

    Args:
        d_hat_1: (H, W) relative depth of the rollout's first frame.
        d_obs: (H, W) observation depth, metres.
        valid: optional (H, W) bool mask of pixels allowed in the fit.

    Returns:
        DepthFit with the residual map |alpha*D_hat_1+beta - D| on the usable pixels (nan
        elsewhere) and the RMSE over the final inliers.
    """
    d_hat_1 = np.asarray(d_hat_1, dtype=np.float64)
    d_obs = np.asarray(d_obs, dtype=np.float64)
    if d_hat_1.ndim != 2:
        raise ValueError(f"fit_affine: d_hat_1 should have shape (H, W), got {d_hat_1.shape}.")
    if d_obs.shape != d_hat_1.shape:
        raise ValueError(f"fit_affine: d_obs should have shape {d_hat_1.shape} like d_hat_1, got {d_obs.shape}.")
    usable = np.isfinite(d_hat_1) & np.isfinite(d_obs) & (d_hat_1 > 0) & (d_obs > 0)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != d_hat_1.shape:
            raise ValueError(f"fit_affine: valid should have shape {d_hat_1.shape}, got {valid.shape}.")
        usable &= valid
    x = d_hat_1[usable]
    y = d_obs[usable]
    if x.size < 3:
        raise ValueError(
            f"fit_affine: only {x.size} pixels have valid depth in both maps; need at least 3 "
            "(check that the observation depth and the rollout's depth overlap)."
        )
    inl = np.ones(x.size, dtype=bool)
    alpha, beta = lstsq_line(x, y)
    if robust:
        for _ in range(max(iterations, 0)):
            r = alpha * x + beta - y
            dev = np.abs(r - np.median(r))  # about the median: the first fit may be offset by outliers
            thr = max(threshold_sigma * 1.4826 * np.median(dev), 1e-9)
            new = dev <= thr
            if new.sum() < max(3, x.size // 10):
                break
            alpha, beta = lstsq_line(x[new], y[new])
            if np.array_equal(new, inl):
                inl = new
                break
            inl = new
    res = np.abs(alpha * x + beta - y)
    residual_map = np.full(d_hat_1.shape, np.nan, dtype=np.float32)
    residual_map[usable] = res.astype(np.float32)
    return DepthFit(
        alpha=float(alpha),
        beta=float(beta),
        residual_rmse=float(np.sqrt(np.mean(res[inl] ** 2))),
        inlier_fraction=float(inl.mean()),
        residual_map=residual_map,
        space="depth",
    )


def lstsq_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Closed-form least squares of y ~ a x + b (centred for conditioning)."""
    mx, my = x.mean(), y.mean()
    dx = x - mx
    var = float(np.dot(dx, dx))
    a = float(np.dot(dx, y - my) / var) if var > 0 else 1.0
    return a, float(my - a * mx)


# ----------------------------------------------------------------------------------------------
# Lifting
# ----------------------------------------------------------------------------------------------


def lift(
    track: Track2D,
    depth_frames: np.ndarray,
    fit: DepthFit,
    camera: Camera,
    *,
    backend: str = "unknown",
    window: int = 5,
) -> Track3D:
    """Lift 2D tracks to world 3D with calibrated depth D_t = alpha * D_hat_t + beta.

    Depth at each tracked pixel is sampled robustly (`sample_depth`: median of the valid pixels in
    a `window` box, bilinear on smooth surfaces). A point is valid where it is visible and has valid
    depth; invalid points are nan in `xyz` (not carried from the last valid value).

    Args:
        track: the 2D tracks of one rollout, (T, K).
        depth_frames: (T, H, W) relative depth from a `VideoDepth` backend; 0 = unknown.
        fit: the affine calibration of frame 0 against the observation depth.
        camera: the observation camera.
        backend: the depth backend's name, recorded in the result.
    """
    depth_frames = np.asarray(depth_frames)
    uv = np.asarray(track.uv, dtype=np.float64)
    if uv.ndim != 3 or uv.shape[2] != 2:
        raise ValueError(f"lift: track.uv should have shape (T, K, 2), got {uv.shape}.")
    T, Kn = uv.shape[:2]
    if depth_frames.ndim != 3 or depth_frames.shape[0] != T:
        raise ValueError(f"lift: depth_frames should have shape ({T}, H, W) like track.uv, got {depth_frames.shape}.")
    if np.shape(track.visible) != (T, Kn):
        raise ValueError(f"lift: track.visible should have shape ({T}, {Kn}), got {np.shape(track.visible)}.")
    d_rel = sample_depth(depth_frames, uv, window=window)
    z = fit.alpha * d_rel + fit.beta
    valid = np.asarray(track.visible, dtype=bool) & np.isfinite(z) & (z > 0)
    z = np.where(valid, z, np.nan)
    xyz = backproject(uv.reshape(-1, 2), z.reshape(-1), camera).reshape(T, Kn, 3)
    xyz[~valid] = np.nan
    return Track3D(rollout=track.rollout, xyz=xyz, valid=valid, depth_fit=fit, backend=backend)
