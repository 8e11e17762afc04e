"""2D keypoint tracking through a rollout (paper Sec. III-B, step (i): CoTracker in the paper).

The embedded backend is OpenCV's pyramidal Lucas-Kanade, frame to frame from the query points at
frame 0, with a forward-backward check and an appearance check. It sees only the frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from pipeline.context import StageContext
from pipeline.types import Rollout, Track2D


class Tracker(Protocol):
    """A point tracker: follows query points given at frame 0 through one rollout."""

    name: str

    def track(self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext) -> Track2D:
        """Track (K, 2) query pixels from frame 0; returns (T, K) tracks."""
        ...


@dataclass(frozen=True)
class LKConfig:
    """Pyramidal Lucas-Kanade parameters and the checks that declare a point lost."""

    win: int = 21  # search window side, pixels
    levels: int = 3  # pyramid levels above the base image
    fb_threshold_px: float = 1.5  # forward-backward error above which a point is lost
    max_patch_error: float = 20.0  # LK's mean absolute patch difference (0..255) above which it is lost
    max_iter: int = 30
    epsilon: float = 0.01
    min_eig_threshold: float = 1e-4
    border_px: float = 0.0  # a point closer than this to the image border is lost


def lk_step(
    prev: np.ndarray, nxt: np.ndarray, pts: np.ndarray, config: LKConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One forward-backward LK step between two grey images.

    Args:
        prev, nxt: (H, W) uint8 grey images.
        pts: (P, 2) float positions in `prev`.

    Returns:
        new positions (P, 2) float64, ok (P,) bool (all checks passed), fb error (P,) float64 px.
    """
    P = pts.shape[0]
    if P == 0:
        return np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0)
    H, W = prev.shape
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, config.max_iter, config.epsilon)
    lk = dict(
        winSize=(config.win, config.win),
        maxLevel=config.levels,
        criteria=criteria,
        minEigThreshold=config.min_eig_threshold,
    )
    p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)
    p1, st1, err1 = cv2.calcOpticalFlowPyrLK(prev, nxt, p0, None, **lk)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(nxt, prev, p1, None, **lk)
    p1 = p1.reshape(-1, 2).astype(np.float64)
    fb = np.linalg.norm(p0b.reshape(-1, 2).astype(np.float64) - pts, axis=1)
    b = config.border_px
    inside = (p1[:, 0] >= b) & (p1[:, 0] <= W - 1 - b) & (p1[:, 1] >= b) & (p1[:, 1] <= H - 1 - b)
    ok = (
        (st1.reshape(-1) == 1)
        & (st2.reshape(-1) == 1)
        & np.isfinite(fb)
        & (fb <= config.fb_threshold_px)
        & (err1.reshape(-1) <= config.max_patch_error)
        & inside
    )
    return p1, ok, fb


class LucasKanadeTracker:
    """Embedded tracker: OpenCV pyramidal LK with a forward-backward check (not CoTracker3).

    Tracks frame to frame. A point is visible while LK converges both ways, the forward-backward
    error is within `fb_threshold_px`, the patch error is within `max_patch_error` and the point is
    inside the image. Once lost a point stays lost (no re-detection): its `uv` keeps the last
    tracked position, `visible` is False and `fb_error` is nan from the frame after the loss on
    (the frame of the loss records the error that was measured).
    """

    name = "embedded:opencv-lk"

    def __init__(self, config: LKConfig = LKConfig()):
        if config.win < 3 or config.win % 2 == 0:
            raise ValueError(f"LKConfig.win: expected an odd window >= 3, got {config.win}.")
        if config.levels < 0:
            raise ValueError(f"LKConfig.levels: expected >= 0, got {config.levels}.")
        self.config = config

    def track(self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext | None = None) -> Track2D:
        """Track `query_uv` (K, 2) pixels given at frame 0 through `rollout.frames`."""
        ctx = ctx or StageContext()
        frames = np.asarray(rollout.frames)
        if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8:
            raise ValueError(
                f"LucasKanadeTracker.track: rollout.frames should be (T, H, W, 3) uint8, got "
                f"{frames.shape} {frames.dtype}."
            )
        q = np.asarray(query_uv, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 2:
            raise ValueError(f"LucasKanadeTracker.track: query_uv should have shape (K, 2), got {q.shape}.")
        T, H, W = frames.shape[:3]
        Kn = q.shape[0]
        uv = np.zeros((T, Kn, 2))
        visible = np.zeros((T, Kn), dtype=bool)
        fb_error = np.full((T, Kn), np.nan)
        uv[0] = q
        b = self.config.border_px
        visible[0] = (
            np.isfinite(q).all(axis=1) & (q[:, 0] >= b) & (q[:, 0] <= W - 1 - b) & (q[:, 1] >= b) & (q[:, 1] <= H - 1 - b)
        )
        fb_error[0] = 0.0
        gray_prev = cv2.cvtColor(np.ascontiguousarray(frames[0]), cv2.COLOR_RGB2GRAY)
        for t in range(1, T):
            ctx.check()
            gray = cv2.cvtColor(np.ascontiguousarray(frames[t]), cv2.COLOR_RGB2GRAY)
            uv[t] = uv[t - 1]
            active = np.flatnonzero(visible[t - 1])
            if active.size:
                p1, ok, fb = lk_step(gray_prev, gray, uv[t - 1, active], self.config)
                uv[t, active] = np.where(ok[:, None], p1, uv[t - 1, active])
                visible[t, active] = ok
                fb_error[t, active] = fb
            gray_prev = gray
            ctx.progress(t / (T - 1), f"tracking rollout {rollout.index}: frame {t + 1}/{T}")
        return Track2D(rollout=rollout.index, uv=uv, visible=visible, fb_error=fb_error, backend=self.name)
