"""Rollout diagnostics beyond the paper: does the video start from the observation, does the camera move?

A VGM is conditioned on the observation image, so frame 0 should reproduce it, and the camera of a
tabletop scene should stay put. Both are measured per rollout, shown in the UI, and used by
selection only when `PipelineConfig.use_diagnostics` is on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Diagnostics, Observation, Rollout
from pipeline.tracking.embedded import LKConfig, lk_step


@dataclass(frozen=True)
class DiagnosticsConfig:
    """How the first-frame error and the camera motion are measured."""

    blur_sigma: float = 1.0  # Gaussian blur before the first-frame difference (codec noise), pixels
    max_features: int = 80  # background corners tracked for camera motion
    min_distance_px: int = 8  # between those corners
    object_margin_px: int = 8  # corners closer than this to an object mask are not used
    ransac_px: float = 1.0  # RANSAC inlier threshold of the similarity fit
    min_points: int = 6  # below this many tracked corners a frame's motion is carried from the last
    # Background corners move little, so one LK pass suffices (no fine second try).
    lk: LKConfig = field(default_factory=lambda: LKConfig(fb_threshold_px=1.0, fine_levels=None, max_iter=15))


def first_frame_error(frame0: np.ndarray, image: np.ndarray, blur_sigma: float = 1.0) -> float:
    """Mean absolute RGB difference in [0, 1] between two (H, W, 3) uint8 images (resized to `image`)."""
    if frame0.shape[:2] != image.shape[:2]:
        frame0 = cv2.resize(frame0, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_AREA)
    a = frame0.astype(np.float32)
    b = image.astype(np.float32)
    if blur_sigma > 0:
        a = cv2.GaussianBlur(a, (0, 0), blur_sigma)
        b = cv2.GaussianBlur(b, (0, 0), blur_sigma)
    return float(np.mean(np.abs(a - b)) / 255.0)


def camera_motion(
    frames: np.ndarray,
    background: np.ndarray | None = None,
    config: DiagnosticsConfig = DiagnosticsConfig(),
    ctx: StageContext | None = None,
) -> np.ndarray:
    """(T,) apparent camera displacement relative to frame 0, pixels.

    Corners on the background (away from object masks) are tracked frame to frame with LK and a
    forward-backward check; each frame a similarity transform from their frame-0 positions is fitted
    with RANSAC (so corners on moving objects and occluded corners drop out), and the motion is the
    mean displacement that transform gives the corners. Frames with too few corners carry the last
    estimate.

    Args:
        frames: (T, H, W, 3) uint8.
        background: optional (H, W) bool, True where the scene is static background.
    """
    ctx = ctx or StageContext()
    T, H, W = frames.shape[:3]
    gray0 = cv2.cvtColor(np.ascontiguousarray(frames[0]), cv2.COLOR_RGB2GRAY)
    mask = None
    if background is not None:
        bg = np.asarray(background, dtype=bool)
        if bg.shape != (H, W):
            bg = cv2.resize(bg.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
        m = config.object_margin_px
        mask = cv2.erode(bg.astype(np.uint8) * 255, np.ones((2 * m + 1, 2 * m + 1), np.uint8)) if m > 0 else bg.astype(np.uint8) * 255
    corners = cv2.goodFeaturesToTrack(
        gray0, maxCorners=config.max_features, qualityLevel=0.01, minDistance=config.min_distance_px, mask=mask
    )
    motion = np.zeros(T)
    if corners is None:
        return motion
    p0 = corners.reshape(-1, 2).astype(np.float64)
    cur = p0.copy()
    alive = np.ones(len(p0), dtype=bool)
    prev = gray0
    for t in range(1, T):
        ctx.check()
        gray = cv2.cvtColor(np.ascontiguousarray(frames[t]), cv2.COLOR_RGB2GRAY)
        idx = np.flatnonzero(alive)
        if idx.size:
            p1, ok, _ = lk_step(prev, gray, cur[idx], config.lk)
            cur[idx] = p1
            alive[idx] = ok
        prev = gray
        idx = np.flatnonzero(alive)
        motion[t] = motion[t - 1]
        if idx.size >= config.min_points:
            A, inl = cv2.estimateAffinePartial2D(
                p0[idx].astype(np.float32), cur[idx].astype(np.float32), method=cv2.RANSAC, ransacReprojThreshold=config.ransac_px
            )
            if A is not None:
                sel = p0[idx][inl.reshape(-1).astype(bool)] if inl is not None and inl.any() else p0[idx]
                moved = sel @ A[:, :2].T + A[:, 2]
                motion[t] = float(np.mean(np.linalg.norm(moved - sel, axis=1)))
        ctx.progress(t / max(T - 1, 1), f"camera motion: frame {t + 1}/{T}")
    return motion


def diagnose(
    rollout: Rollout, obs: Observation, config: DiagnosticsConfig = DiagnosticsConfig(), ctx: StageContext | None = None
) -> Diagnostics:
    """First-frame consistency and camera motion of one rollout against the observation."""
    ctx = ctx or StageContext()
    frames = np.asarray(rollout.frames)
    if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8 or frames.shape[0] < 1:
        raise ValueError(f"diagnose: rollout.frames should be (T, H, W, 3) uint8 with T >= 1, got {frames.shape} {frames.dtype}.")
    rgb = np.asarray(obs.rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"diagnose: obs.rgb should be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}.")
    ffe = first_frame_error(frames[0], rgb, config.blur_sigma)
    background = np.asarray(obs.instance_masks) == 0 if obs.instance_masks is not None else None
    motion = camera_motion(frames, background, config, ctx)
    return Diagnostics(
        rollout=rollout.index,
        first_frame_error=ffe,
        camera_motion_px=motion,
        camera_motion_max_px=float(motion.max()) if motion.size else 0.0,
    )
