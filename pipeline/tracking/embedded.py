"""The embedded tracking backend (the paper uses CoTracker3: `cotracker3.py`).

It is OpenCV's pyramidal Lucas-Kanade, frame to frame from the query points at
frame 0, with a forward-backward check and an appearance check. It sees only the frames.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Rollout, Track2D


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
    reacquire_px: float = 3.0  # a re-acquired point must land this close to its neighbours' prediction
    fine_win: int = 9  # second try for points the coarse step lost: this window ...
    fine_levels: int | None = 1  # ... and this many pyramid levels (None: no second try)
    support_per_instance: int = 24  # support corners tracked per instance when a support mask is given
    chroma_tol: float | None = None  # e.g. 0.07: a visible point whose colour (rg chromaticity,
    # robust to shading) is this far from every pixel of its frame-0 3x3 neighbourhood is lost: LK
    # runs on grey levels and follows a grey occluder (the gripper) sliding over a coloured object.
    # Off by default: measured on the tabletop it fixes place-securely but breaks stack, where the
    # points that slid onto the gripper were the only ones still following the carried block.
    reacquire_support: bool = True  # lost support points are re-acquired too (every fourth frame)
    redetect_score: float = 0.8  # an instance with no visible point is searched for by its frame-0
    # appearance (colour, masked, a few scales); a match at least this good (normalised
    # correlation) proposes where its points went, each then verified by LK from frame 0
    redetect_scales: tuple[float, ...] = (0.85, 1.0, 1.15, 1.3)
    redetect_px: float = 4.0  # a re-detected point must land this close to the match's prediction
    redetect_min_points: int = 3  # ... and at least this many of the instance's points must pass


def lk_step(
    prev: np.ndarray, nxt: np.ndarray, pts: np.ndarray, config: LKConfig, init: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One forward-backward LK step between two grey images.

    Args:
        prev, nxt: (H, W) uint8 grey images.
        pts: (P, 2) float positions in `prev`.
        init: optional (P, 2) initial guesses of the positions in `nxt`.

    Returns:
        new positions (P, 2) float64, ok (P,) bool (all checks passed), fb error (P,) float64 px.
    """
    P = pts.shape[0]
    if P == 0:
        return np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0)
    H, W = prev.shape[:2]
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, config.max_iter, config.epsilon)
    lk = dict(
        winSize=(config.win, config.win),
        maxLevel=config.levels,
        criteria=criteria,
        minEigThreshold=config.min_eig_threshold,
    )
    p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)
    A, B = prev, nxt
    if init is None:
        p1, st1, err1 = cv2.calcOpticalFlowPyrLK(A, B, p0, None, **lk)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(B, A, p1, None, **lk)
    else:
        guess = np.ascontiguousarray(init, dtype=np.float32).reshape(-1, 1, 2)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st1, err1 = cv2.calcOpticalFlowPyrLK(A, B, p0, guess.copy(), flags=flags, **lk)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(B, A, p1, p0.copy(), flags=flags, **lk)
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
    if config.fine_levels is not None and not ok.all() and config.levels != config.fine_levels:
        # Coarse pyramid levels see a large moving occluder (a gripper entering the window) and
        # follow it; a small, shallow window decides for the points the coarse step lost.
        fine = replace(config, win=config.fine_win, levels=config.fine_levels, fine_levels=None)
        bad = np.flatnonzero(~ok)
        p1b, okb, fbb = lk_step(prev, nxt, pts[bad], fine, None if init is None else init[bad])
        p1[bad[okb]] = p1b[okb]
        fb[bad[okb]] = fbb[okb]
        ok[bad[okb]] = True
    return p1, ok, fb


_DARK = 60.0  # r+g+b below which chromaticity is too noisy to compare (shadows, black parts)


def _chroma(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) colours -> (..., 2) rg chromaticity; nan where too dark to tell."""
    rgb = np.asarray(rgb, dtype=np.float64)
    s = rgb.sum(axis=-1, keepdims=True)
    c = rgb[..., :2] / np.maximum(s, 1e-9)
    return np.where(s >= _DARK, c, np.nan)


def _neighbourhood_chroma(frame: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(P, 9, 2) chromaticity of the 3x3 pixels around each point of `frame`."""
    H, W = frame.shape[:2]
    ui = np.clip(np.rint(pts[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.rint(pts[:, 1]).astype(int), 0, H - 1)
    o = np.array([-1, 0, 1])
    uu = np.clip(ui[:, None, None] + o[None, None, :], 0, W - 1)
    vv = np.clip(vi[:, None, None] + o[None, :, None], 0, H - 1)
    return _chroma(frame[vv, uu].reshape(pts.shape[0], 9, 3))


def _colour_matches(frame: np.ndarray, pts: np.ndarray, ref: np.ndarray, tol: float) -> np.ndarray:
    """(P,) bool: the pixel at each point has a colour within `tol` of one of its reference pixels
    (True where either is too dark to compare)."""
    if pts.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    H, W = frame.shape[:2]
    ui = np.clip(np.rint(pts[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.rint(pts[:, 1]).astype(int), 0, H - 1)
    c = _chroma(frame[vi, ui])
    d = np.linalg.norm(ref - c[:, None, :], axis=2)
    unknown = ~np.isfinite(c).all(axis=1) | ~np.isfinite(ref).all(axis=2).any(axis=1)
    with np.errstate(invalid="ignore"):
        near = (np.where(np.isfinite(d), d, np.inf) <= tol).any(axis=1)
    return near | unknown


class LucasKanadeTracker:
    """Embedded tracker: OpenCV pyramidal LK with a forward-backward check (not CoTracker3).

    Tracks frame to frame. A point is visible while LK converges both ways, the forward-backward
    error is within `fb_threshold_px`, the patch error is within `max_patch_error` and the point is
    inside the image. A lost point is re-acquired when it can be: every later frame it is tracked
    again from the last frame it was seen in, starting from where its nearest visible neighbours
    (in the first frame) say it went, and it is visible again if that long-range step passes the
    same checks. While lost, its `uv` is that prediction, `visible` is False and `fb_error` is nan
    (the frame of the loss records the error that was measured). A point whose surface is gone (an
    object vanishing from a generated video) fails the appearance check and stays lost.
    """

    name = "embedded:opencv-lk"

    def __init__(self, config: LKConfig = LKConfig()):
        if config.win < 3 or config.win % 2 == 0:
            raise ValueError(f"LKConfig.win: expected an odd window >= 3, got {config.win}.")
        if config.levels < 0:
            raise ValueError(f"LKConfig.levels: expected >= 0, got {config.levels}.")
        self.config = config

    def track(self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext | None = None, *,
              support_mask: np.ndarray | None = None) -> Track2D:
        """Track `query_uv` (K, 2) pixels given at frame 0 through `rollout.frames`.

        With `support_mask` ((H, W) instance ids of frame 0), up to `support_per_instance` corner
        features per instance are tracked beside the queries; a lost query is then re-acquired
        from the support points of its own instance.
        """
        uv, visible, fb_error, _ = self._track_points(rollout, query_uv, ctx, support_mask)
        Kq = np.asarray(query_uv).shape[0]
        return Track2D(rollout=rollout.index, uv=uv[:, :Kq].copy(), visible=visible[:, :Kq].copy(),
                       fb_error=fb_error[:, :Kq].copy(), backend=self.name)

    def _track_points(self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext | None,
                      support_mask: np.ndarray | None, hook=None):
        """Every point (the queries, then the support points): (T, P, 2) uv, (T, P) visible,
        (T, P) fb error and (P,) instance of each point (0 without a support mask).

        `hook(t, frame_t, images, uv, visible, fb_error, groups)`, when given, is called after frame t
        is tracked and before it seeds frame t + 1 (`images`: the LK images of frames 0..t): it may
        correct frame t's points in place."""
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
        if support_mask is not None and np.shape(support_mask) != (H, W):
            raise ValueError(f"LucasKanadeTracker.track: support_mask should have shape ({H}, {W}), "
                             f"got {np.shape(support_mask)}.")
        gray0 = self._image(frames[0])
        pts0, groups = self._with_support(q, cv2.cvtColor(np.ascontiguousarray(frames[0]), cv2.COLOR_RGB2GRAY),
                                          support_mask)
        Kq, Kn = q.shape[0], pts0.shape[0]
        uv = np.zeros((T, Kn, 2))
        visible = np.zeros((T, Kn), dtype=bool)
        fb_error = np.full((T, Kn), np.nan)
        uv[0] = pts0
        b = self.config.border_px
        visible[0] = (np.isfinite(pts0).all(axis=1) & (pts0[:, 0] >= b) & (pts0[:, 0] <= W - 1 - b)
                      & (pts0[:, 1] >= b) & (pts0[:, 1] <= H - 1 - b))
        fb_error[0] = 0.0
        grays = [gray0]
        templates = self._templates(frames[0], support_mask, pts0, groups) if support_mask is not None else []
        ref_chroma = None if self.config.chroma_tol is None else _neighbourhood_chroma(frames[0], pts0)
        last_seen = np.zeros(Kn, dtype=int)  # the last frame each point was visible in
        d0 = np.linalg.norm(pts0[:, None, :] - pts0[None, :, :], axis=2)
        np.fill_diagonal(d0, np.inf)
        if support_mask is not None:  # guidance only from points of the same instance
            d0[groups[:, None] != groups[None, :]] = np.inf
        for t in range(1, T):
            ctx.check()
            gray = self._image(frames[t])
            grays.append(gray)
            uv[t] = uv[t - 1]
            active = np.flatnonzero(visible[t - 1])
            if active.size:
                p1, ok, fb = lk_step(grays[t - 1], gray, uv[t - 1, active], self.config)
                uv[t, active] = np.where(ok[:, None], p1, uv[t - 1, active])
                visible[t, active] = ok
                fb_error[t, active] = fb
            lost = np.flatnonzero(~visible[t])
            lost = lost[visible[last_seen[lost], lost]]
            # Re-acquisition is tried for the queries every frame and for support points every
            # fourth frame: they only guide, and there are many of them.
            if t % 4 or not self.config.reacquire_support:
                lost = lost[lost < Kq]
            if lost.size:
                self._reacquire(t, lost, grays, uv, visible, fb_error, last_seen, d0)
            if templates:
                self._redetect(t, frames[t], templates, groups, grays, uv, visible, fb_error)
            if ref_chroma is not None:
                vis = np.flatnonzero(visible[t])
                off = ~_colour_matches(frames[t], uv[t, vis], ref_chroma[vis], self.config.chroma_tol)
                visible[t, vis[off]] = False
                fb_error[t, vis[off]] = np.nan
            if hook is not None:
                hook(t, frames[t], grays, uv, visible, fb_error, groups)
            last_seen[visible[t]] = t
            ctx.progress(t / (T - 1), f"tracking rollout {rollout.index}: frame {t + 1}/{T}")
        return uv, visible, fb_error, groups

    def _image(self, frame: np.ndarray) -> np.ndarray:
        """The image LK runs on: grey levels."""
        return cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)

    def _with_support(self, q: np.ndarray, gray0: np.ndarray, support_mask: np.ndarray | None):
        """The queries followed by support corners per instance; and each point's instance."""
        if support_mask is None or self.config.support_per_instance <= 0:
            return q, np.zeros(q.shape[0], dtype=int)
        H, W = gray0.shape
        qi = np.clip(np.rint(q).astype(int), [0, 0], [W - 1, H - 1])
        groups = [np.asarray(support_mask)[qi[:, 1], qi[:, 0]].astype(int)]
        pts = [q]
        for iid in np.unique(support_mask):
            if iid == 0:
                continue
            m = cv2.erode((np.asarray(support_mask) == iid).astype(np.uint8), np.ones((5, 5), np.uint8))
            if m.sum() < 16:
                continue
            c = cv2.goodFeaturesToTrack(gray0, self.config.support_per_instance, 0.01, 3, mask=m)
            if c is None:
                continue
            c = c.reshape(-1, 2).astype(np.float64)
            pts.append(c)
            groups.append(np.full(c.shape[0], int(iid)))
        return np.concatenate(pts), np.concatenate(groups)

    def _templates(self, frame0: np.ndarray, support_mask: np.ndarray, pts0: np.ndarray, groups: np.ndarray):
        """Per instance: its frame-0 colour patch and mask (bounding box), for re-detection."""
        out = []
        if self.config.redetect_score is None or self.config.redetect_score > 1.0:
            return out
        m_all = np.asarray(support_mask)
        for iid in np.unique(groups):
            if iid == 0:
                continue
            m = (m_all == iid).astype(np.uint8)
            if m.sum() < 64:
                continue
            ys, xs = np.nonzero(m)
            x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
            idx = np.flatnonzero(groups == iid)
            out.append((int(iid), idx, np.ascontiguousarray(frame0[y0:y1, x0:x1]).astype(np.float32),
                        m[y0:y1, x0:x1].astype(np.float32), np.array([x0, y0], dtype=np.float64)))
        return out

    def _redetect(self, t, frame, templates, groups, grays, uv, visible, fb_error) -> None:
        """Find instances none of whose points is visible at frame t by appearance (CoTracker's
        global context, in the small): the best masked colour match of the instance's frame-0 patch,
        at a few scales, predicts each point; LK from frame 0 confirms it point by point."""
        cfg = self.config
        # The search runs at half resolution (a sixteenth of the work); LK refines every point.
        full = np.ascontiguousarray(frame).astype(np.float32)
        img = cv2.resize(full, (full.shape[1] // 2, full.shape[0] // 2), interpolation=cv2.INTER_AREA)
        H, W = img.shape[:2]
        for iid, idx, tpl, msk, origin in templates:
            if visible[t, idx].sum() >= max(cfg.redetect_min_points, 0.25 * idx.size):
                continue
            best = (-np.inf, None, None)
            for sc in cfg.redetect_scales:
                th, tw = int(round(tpl.shape[0] * sc / 2)), int(round(tpl.shape[1] * sc / 2))
                if th < 4 or tw < 4 or th >= H or tw >= W:
                    continue
                ts = cv2.resize(tpl, (tw, th), interpolation=cv2.INTER_LINEAR)
                ms = (cv2.resize(msk, (tw, th), interpolation=cv2.INTER_NEAREST) > 0.5).astype(np.float32)
                if ms.sum() < 8:
                    continue
                r = cv2.matchTemplate(img, ts, cv2.TM_CCOEFF_NORMED, mask=np.dstack([ms] * 3))
                r = np.where(np.isfinite(r), r, -1.0)
                _, v, _, loc = cv2.minMaxLoc(r)
                if v > best[0]:
                    best = (v, sc, 2.0 * np.array(loc, dtype=np.float64))
            score, sc, loc = best
            if sc is None or score < cfg.redetect_score:
                continue
            pred = loc + sc * (uv[0, idx] - origin)
            p1, ok, fb = lk_step(grays[0], grays[t], uv[0, idx], cfg, init=pred)
            ok &= np.linalg.norm(p1 - pred, axis=1) <= cfg.redetect_px * max(sc, 1.0)
            if ok.sum() < min(cfg.redetect_min_points, idx.size):
                continue
            # The match outvotes the few points still called visible: those it cannot confirm
            # were most likely dragged off the instance by an occluder passing over it.
            good, bad = idx[ok], idx[~ok]
            uv[t, good] = p1[ok]
            visible[t, good] = True
            fb_error[t, good] = fb[ok]
            uv[t, bad] = pred[~ok]
            visible[t, bad] = False
            fb_error[t, bad] = np.nan

    def _reacquire(self, t, lost, grays, uv, visible, fb_error, last_seen, d0) -> None:
        """Track lost points from the frame they were last seen in straight to frame t."""
        for a in np.unique(last_seen[lost]):
            idx = lost[last_seen[lost] == a]
            pred = uv[a, idx].copy()
            guided = np.zeros(idx.size, dtype=bool)
            for j, k in enumerate(idx):
                both = np.flatnonzero(visible[a] & visible[t])
                both = both[np.argsort(d0[k, both])][:3]
                both = both[d0[k, both] < 60.0]
                if both.size:
                    pred[j] += np.median(uv[t, both] - uv[a, both], axis=0)
                    guided[j] = True
            p1, ok, fb = lk_step(grays[a], grays[t], uv[a, idx], self.config, init=pred)
            # A long-range match must agree with where the neighbours say the point went; with no
            # neighbour to ask, it must be an exact forward-backward match instead.
            near = np.linalg.norm(p1 - pred, axis=1) <= self.config.reacquire_px
            ok &= np.where(guided, near, fb <= 0.25 * self.config.fb_threshold_px)
            uv[t, idx] = np.where(ok[:, None], p1, pred)
            visible[t, idx] = ok
            fb_error[t, idx] = np.where(ok, fb, np.nan)
