"""The embedded tracker with rigid support: LK on many points per object, each object's motion fitted.

A point tracker alone loses the small objects of the tabletop: the gripper covers the carried
object, its shadow sweeps over it, and LK follows the occluder's edge. In the spirit of CoTracker's
support grid, this tracker follows many support points on each instance (OpenCV LK, `embedded.py`,
on rg chromaticity beside grey levels, which a shadow changes little) and fits, every frame and from
that frame's evidence only, the instance's rigid motion: the support points' 3D positions at frame 0
come from the observation's depth, and a RANSAC PnP maps them onto their pixels of frame t.

- Before the fit, every point is measured again against its frame-0 appearance, LK started where
  the predicted motion (constant velocity) puts it, shifted, for an object lost since its last
  fit, by how far the points LK still follows frame to frame went: such a measurement does not drift.
- A visible point the fit rejects (it slid onto the grey gripper, or LK followed the occluder) is
  dropped; after a clear fit a dropped point is put back where the motion puts it once its
  frame-0 colour shows there again.
- A keypoint whose own track is lost or off its object's motion is placed by the motion (only where
  the motion interpolates the points that fixed it); it is visible where its frame-0 colour shows at
  that pixel and most of its support neighbourhood is seen (a grey gripper over it hides it).
- Where the fit fails (too few points, or too few of them move rigidly: a deforming object, a
  vanished one) nothing is imposed: the keypoints keep their own LK tracks. A jump the pixels show
  (a teleport) is found by the LK tracker's appearance search and fitted in that frame.
- The object's own pixels check every fit (`photometric.py`). A fit that turns the object or
  changes its range more than it can have in the frames since the last fit is refused (a cube's
  quarter turn; the range PnP knows least). A fit is taken only where it explains the object's
  colours clearly better than the last pose; else the last pose is kept (support points sliding
  with an occluder over a still object fit a motion it never made), and, with no fit at all, only
  while the object's pixels there do not show the table it uncovered by moving.

Optionally (`carry`, off by default: measured, see its comment), an object that left its place
unseen moves with what covers it (`carry.py`).

The support tracks and the fitted motions travel with the keypoints' tracks (`Track2D.support_*`):
lifting carries the keypoints by the same motion in 3D, its range corrected by the video depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Observation, Rollout, Track2D
from pipeline.tracking.embedded import LKConfig, LucasKanadeTracker, _chroma, _neighbourhood_chroma, lk_step
from pipeline.tracking.carry import carried_pose
from pipeline.tracking.photometric import PhotometricConfig, check_pose, object_model
from pipeline.tracking.photometric import project_points as _project


def _small_lk() -> LKConfig:
    """LK with small windows and few levels: what a re-measurement against a prediction needs."""
    return LKConfig(win=9, levels=2, fine_levels=None, max_patch_error=40.0, fb_threshold_px=1.0)


@dataclass(frozen=True)
class RigidSupportConfig:
    """The LK tracker's parameters and the per-frame rigid fit of every instance."""

    lk: LKConfig = field(default_factory=lambda: LKConfig(
        support_per_instance=40, max_patch_error=60.0, chroma_tol=0.07, reacquire_support=False))  # the fits re-find them
    min_points: int = 6  # fewer visible support points with depth than this: no fit in that frame
    ransac_px: float = 1.5  # reprojection error of a PnP inlier, pixels
    min_inlier_fraction: float = 0.6  # fewer rigid inliers than this among the visible points: no fit
    agree_px: float = 0.75  # a keypoint's own track this close to its object's motion is kept
    neighbour_px: float = 6.0  # support points this close to a keypoint (frame 0) are its neighbourhood
    neighbour_seen_fraction: float = 0.34  # fewer of them seen than this: the keypoint is covered
    extent_px: float = 4.0  # a keypoint this far outside the fit's inliers (image box) keeps its own track
    chroma_tol: float = 0.07  # rg-chromaticity distance within which a pixel shows a point's frame-0 colour
    ransac_iterations: int = 60
    revive_inlier_fraction: float = 0.8  # dropped points are put back only after a fit this clear
    anchor_lk: LKConfig | None = field(default_factory=_small_lk)  # frame 0 -> t
    anchor_search_px: float = 12.0  # an anchored measurement this far from the prediction is refused
    grey_weight: float = 0.5  # weight of the grey levels beside the chromaticity in the image LK runs on
    photometric: PhotometricConfig | None = field(default_factory=PhotometricConfig)  # the dense check (None: off)
    report_motion: bool = True  # the fitted motions travel with the tracks (`Track2D.support_motion`)
    min_matched: float = 0.15  # a pose under which fewer of the object's pixels match is no fit
    hold_margin: float = 0.15  # the last pose is kept unless the fit leaves this much less of the object's
    # colours unexplained (mean capped residual, 0..255): a flat, even surface is explained by many poses
    hold_max_revealed: float = 0.15  # without a fit, the last pose is kept only where fewer of the object's
    # pixels there show what stood around it at frame 0 (the table it uncovered by moving)
    range_step_m: float = 0.05  # a fit whose object range changed more than this per frame since the last fit ...
    range_cap_m: float = 0.2  # ... or more than this in all is refused (its pixels cannot fix the range)
    turn_step_deg: float = 25.0  # a fit that turned the object more than this per frame since the last fit ...
    turn_cap_deg: float = 60.0  # ... or more than this in all is refused: a cube's faces map onto each
    # other by a quarter turn, so points sliding over a covered cube fit one as well as no motion
    carry: bool = False  # an object that left its place unseen moves with what covered it (`carry.py`). Off: it
    # follows a carried block in the image (place-securely, seed 203: 180 px -> 12 px) but its range stays
    # where it was last seen (lifted 2-12 cm off), and on `bench tracking` seeds 100-101 it rejected 43 of 96
    # clean rollouts against 42 without it, and the demo's accepted rollout failed.
    carry_lk: LKConfig = field(default_factory=_small_lk)  # t-1 -> t: the still table beside it stays out
    carry_points: int = 60  # pixels of the object's footprint tracked to measure its carrier's motion
    carry_min_points: int = 8  # fewer of them followed by LK: no carrier
    carry_agree_px: float = 1.5  # a footprint pixel this close to the median motion moves with the carrier
    carry_agree_fraction: float = 0.6  # fewer of them than this: the footprint does not move as one
    carry_min_px: float = 0.5  # a carrier that moved less than this did not carry the object away
    carry_max_revealed: float = 0.3  # a carried pose whose pixels show more of what it stood on is refused ...
    carry_margin: float = 0.03  # ... and so is one that does not explain them better than the last pose by this


def _camera_points(uv: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels with their z-depth to camera-frame points (N, 3)."""
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x * z, y * z, z], axis=1)


def instance_depth(depth: np.ndarray, mask: np.ndarray, uv: np.ndarray, ids: np.ndarray, r: int = 1) -> np.ndarray:
    """(N,) median of the valid depth of each point's own instance in a (2r+1)^2 window (nan: none)."""
    H, W = depth.shape
    out = np.full(uv.shape[0], np.nan)
    for n, (u, v) in enumerate(uv):
        if not np.isfinite([u, v]).all():
            continue
        ui, vi = int(round(u)), int(round(v))
        if not (0 <= ui < W and 0 <= vi < H):
            continue
        d = depth[max(vi - r, 0):vi + r + 1, max(ui - r, 0):ui + r + 1]
        m = mask[max(vi - r, 0):vi + r + 1, max(ui - r, 0):ui + r + 1] == ids[n]
        vals = d[m & np.isfinite(d) & (d > 0)]
        if vals.size:
            out[n] = float(np.median(vals))
    return out


def _shows(frame: np.ndarray, uv: np.ndarray, ref: np.ndarray, tol: float) -> np.ndarray:
    """(N,) bool: the pixel at uv is in the image and its colour is a known chromaticity within
    `tol` of one of the point's frame-0 neighbours (a dark or grey-on-dark pixel proves nothing)."""
    H, W = frame.shape[:2]
    ok = np.isfinite(uv).all(axis=1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    out = np.zeros(uv.shape[0], dtype=bool)
    if not ok.any():
        return out
    p = uv[ok]
    ui = np.clip(np.rint(p[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.rint(p[:, 1]).astype(int), 0, H - 1)
    c = _chroma(frame[vi, ui])
    with np.errstate(invalid="ignore"):
        d = np.linalg.norm(ref[ok] - c[:, None, :], axis=2)
        near = (np.where(np.isfinite(d), d, np.inf) <= tol).any(axis=1)
    out[ok] = near
    return out


class _Fit:
    """The per-rollout state of the rigid fits: every instance's points, frame-0 geometry and poses."""

    def __init__(self, cfg: RigidSupportConfig, frame0: np.ndarray, uv0: np.ndarray, groups: np.ndarray,
                 observation: Observation, T: int):
        self.cfg = cfg
        self.K = np.asarray(observation.camera.K, dtype=np.float64)
        z = instance_depth(np.asarray(observation.depth), np.asarray(observation.instance_masks), uv0, groups)
        self.X0 = _camera_points(uv0, np.where(np.isfinite(z), z, 1.0), self.K)
        self.X0[~np.isfinite(z)] = np.nan
        self.ref = _neighbourhood_chroma(frame0, uv0)
        self.groups = groups
        self.instances = [int(i) for i in np.unique(groups) if i != 0]
        self.members = {m: np.flatnonzero((groups == m) & np.isfinite(self.X0).all(axis=1)) for m in self.instances}
        M = len(self.instances)
        self.rvec = np.zeros((T, M, 3))
        self.tvec = np.zeros((T, M, 3))
        self.ok = np.zeros((T, M), dtype=bool)
        self.ok[0] = True
        self.inlier = np.zeros((T, groups.size), dtype=bool)
        self.inlier[0] = np.isfinite(self.X0).all(axis=1)
        self.centres = {m: np.nanmean(self.X0[self.members[m]], axis=0) if self.members[m].size else np.zeros(3)
                        for m in self.instances}  # each instance's frame-0 centre (camera frame)
        self.models: dict[int, object] | None = None
        self._masks = np.asarray(observation.instance_masks)
        self._depth = np.asarray(observation.depth)

    def motions(self, ids: np.ndarray) -> np.ndarray:
        """(T, len(ids), 4, 4) float32 camera-frame motion of the instances `ids` from frame 0; nan
        where no fit."""
        T = self.ok.shape[0]
        out = np.full((T, len(ids), 4, 4), np.nan, dtype=np.float32)
        for k, m in enumerate(ids):
            if int(m) not in self.instances:
                continue
            j = self.instances.index(int(m))
            for t in np.flatnonzero(self.ok[:, j]):
                R, _ = cv2.Rodrigues(self.rvec[t, j])
                out[t, k] = np.eye(4)
                out[t, k, :3, :3], out[t, k, :3, 3] = R, self.tvec[t, j]
        return out

    def predict(self, t: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Instance j's pose at frame t by constant velocity from its last two fitted frames."""
        prev = np.flatnonzero(self.ok[:t, j])
        if prev.size == 0:
            return np.zeros(3), np.zeros(3)
        a = prev[-1]
        if prev.size < 2 or a != t - 1 or prev[-2] != t - 2:
            return self.rvec[a, j].copy(), self.tvec[a, j].copy()
        R1, _ = cv2.Rodrigues(self.rvec[a, j])
        R0, _ = cv2.Rodrigues(self.rvec[a - 1, j])
        dR = R1 @ R0.T
        dt = self.tvec[a, j] - dR @ self.tvec[a - 1, j]
        r, _ = cv2.Rodrigues(dR @ R1)
        return r.reshape(3), dR @ self.tvec[a, j] + dt

    def _anchor(self, t: int, j: int, idx: np.ndarray, images, uv, visible, fb_error) -> None:
        """Re-measure instance j's points against their frame-0 appearance, started where the
        predicted motion puts them: an anchored measurement does not drift and is not dragged by an
        occluder across frames; it replaces the frame-to-frame one where it succeeds."""
        rvec, tvec = self.predict(t, j)
        pred = _project(self.X0[idx], rvec, tvec, self.K)
        if not self.ok[t - 1, j]:
            # Lost since the last fit (carried off under the gripper): the points LK still follows
            # frame to frame say how far the object went; the search starts there.
            seen = visible[t, idx] & np.isfinite(pred).all(axis=1)
            if seen.any():
                pred = pred + np.median(uv[t, idx[seen]] - pred[seen], axis=0)
        fine = np.isfinite(pred).all(axis=1)
        if not fine.any():
            return
        ii, pp = idx[fine], pred[fine]
        p1, ok, fb = lk_step(images[0], images[t], uv[0, ii], self.cfg.anchor_lk, init=pp)
        ok &= np.linalg.norm(p1 - pp, axis=1) <= self.cfg.anchor_search_px
        uv[t, ii[ok]] = p1[ok]
        visible[t, ii[ok]] = True
        fb_error[t, ii[ok]] = fb[ok]

    def __call__(self, t, frame, images, uv, visible, fb_error) -> None:
        """Fit every instance's motion at frame t; drop the points it rejects, revive those it sees again."""
        cfg = self.cfg
        dense = None
        if cfg.photometric is not None:
            if self.models is None:
                self.models = {m: object_model(images[0], self._masks == m, self._depth, self.K,
                                               cfg.photometric.max_pixels, others=(self._masks != 0) & (self._masks != m),
                                               ring_px=cfg.photometric.ring_px)
                               for m in self.instances}
            dense = np.asarray(images[t], dtype=np.float32)
        for j, m in enumerate(self.instances):
            idx = self.members[m]
            if cfg.anchor_lk is not None:
                self._anchor(t, j, idx, images, uv, visible, fb_error)
            sel = idx[visible[t, idx]]
            pnp = None
            if sel.size >= cfg.min_points:
                fit = self._solve(t, j, self.X0[sel], uv[t, sel])
                if fit is not None:
                    err = np.linalg.norm(_project(self.X0[idx], *fit, self.K) - uv[t, idx], axis=1)
                    n_in = int((visible[t, idx] & (err <= cfg.ransac_px)).sum())
                    if n_in >= max(cfg.min_points, cfg.min_inlier_fraction * sel.size):
                        pnp = fit
            model = None if dense is None else self.models.get(m)
            pose, score = (pnp, np.nan) if model is None else self._choose(t, j, model, dense, pnp, images)
            if pose is None:
                continue
            rvec, tvec = pose
            self.rvec[t, j], self.tvec[t, j], self.ok[t, j] = np.reshape(rvec, 3), np.reshape(tvec, 3), True
            pred = _project(self.X0[idx], rvec, tvec, self.K)
            err = np.linalg.norm(pred - uv[t, idx], axis=1)
            tol = cfg.ransac_px if pose is pnp else 2.0 * cfg.ransac_px
            inl = visible[t, idx] & (err <= tol)
            # A visible point off its object's motion is not on its object any more (it slid onto
            # the gripper, or LK followed the occluder): it is dropped.
            off = idx[visible[t, idx] & ~inl]
            visible[t, off] = False
            fb_error[t, off] = np.nan
            # A dropped point comes back where the motion puts it once its own colour shows there
            # (only after a clear fit: a wrong one must not recruit points to itself).
            back = idx[~visible[t, idx]]
            clear = (sel.size >= cfg.min_points and inl.sum() >= cfg.revive_inlier_fraction * sel.size) or (
                np.isfinite(score) and score >= cfg.revive_inlier_fraction)
            if back.size and clear:
                pb = pred[np.searchsorted(idx, back)]
                seen = _shows(frame, pb, self.ref[back], cfg.chroma_tol)
                uv[t, back[seen]] = pb[seen]
                visible[t, back[seen]] = True
                fb_error[t, back[seen]] = 0.0
            self.inlier[t, idx] = visible[t, idx]

    def _choose(self, t: int, j: int, model, dense: np.ndarray, pnp, images):
        """The pose the object's own pixels explain best, and its matched fraction (None: none passes).

        The support points' PnP fit, where there is one, it is a plausible step (`_plausible_step`)
        and it explains the object's colours clearly better than the last pose (`hold_margin`);
        else the last pose (a still object stays still), without a fit only while the object's
        pixels there do not show the table it uncovered (`hold_max_revealed`). Fewer than
        `min_matched` of them explained: no fit."""
        cfg, pc = self.cfg, self.cfg.photometric
        a = np.flatnonzero(self.ok[:t, j])[-1]
        hold = (self.rvec[a, j].copy(), self.tvec[a, j].copy())
        plausible = pnp is not None and self._plausible_step(j, hold, pnp, t - a)
        at_hold = check_pose(model, dense, *hold, self.K, pc.match_tol, revealed=not plausible)
        best, s_best = hold, at_hold.matched
        if plausible:
            at_pnp = check_pose(model, dense, *pnp, self.K, pc.match_tol)
            if at_pnp.cost < at_hold.cost - cfg.hold_margin:
                best, s_best = pnp, at_pnp.matched
        else:
            if cfg.carry and a == t - 1:
                # Covered and moving: what covers it carries it (few of its pixels show), or, where
                # that cannot be measured for a frame, it keeps its velocity.
                carried = carried_pose(model, self.rvec[a, j], self.tvec[a, j], self.centres[self.instances[j]],
                                       images[a], images[t], self.K, cfg)
                for cand in (carried, self._coasted(t, j)):
                    if cand is None:
                        continue
                    at = check_pose(model, dense, *cand, self.K, pc.match_tol, revealed=True)
                    if at.revealed < cfg.carry_max_revealed and (
                            at.revealed < at_hold.revealed - cfg.carry_margin or at.matched > at_hold.matched + cfg.carry_margin):
                        return cand, at.matched
            if at_hold.revealed >= cfg.hold_max_revealed:
                best, s_best = None, -1.0
        if s_best < cfg.min_matched:
            return None, s_best
        return best, s_best

    def _coasted(self, t: int, j: int):
        """The constant-velocity pose at t (`predict`) where it moved the object since t-1, else None."""
        rvec, tvec = self.predict(t, j)
        if np.abs(tvec - self.tvec[t - 1, j]).max() < 1e-6:
            return None
        return rvec, tvec

    def _plausible_step(self, j: int, hold, pose, gap: int) -> bool:
        """Whether `pose` is a motion the object can have made in `gap` frames since `hold`: it turned
        at most `turn_step_deg` per frame (and `turn_cap_deg` in all) and its range changed at most
        `range_step_m` per frame (and `range_cap_m`): what its pixels cannot tell apart."""
        cfg = self.cfg
        c = self.centres[self.instances[j]]
        R_hold = cv2.Rodrigues(np.reshape(hold[0], 3).astype(np.float64))[0]
        R_new = cv2.Rodrigues(np.reshape(pose[0], 3).astype(np.float64))[0]
        r_hold = np.linalg.norm(R_hold @ c + np.reshape(hold[1], 3))
        r_new = np.linalg.norm(R_new @ c + np.reshape(pose[1], 3))
        turn = np.degrees(np.arccos(np.clip((np.trace(R_new @ R_hold.T) - 1) / 2, -1.0, 1.0)))
        return bool(abs(r_new - r_hold) <= min(cfg.range_step_m * gap, cfg.range_cap_m)
                    and turn <= min(cfg.turn_step_deg * gap, cfg.turn_cap_deg))

    def _solve(self, t: int, j: int, X: np.ndarray, uv: np.ndarray):
        """RANSAC PnP from the last pose (and from scratch when that fails), refined on the inliers."""
        cfg = self.cfg
        K = self.K
        obj = np.ascontiguousarray(X, dtype=np.float64)
        img = np.ascontiguousarray(uv, dtype=np.float64)
        best = None
        for guess in (True, False):
            rvec, tvec = self.predict(t, j)
            if not guess:
                rvec, tvec = np.zeros(3), np.zeros(3)
            try:
                ok, rvec, tvec, inl = cv2.solvePnPRansac(
                    obj, img, K, None, rvec.reshape(3, 1), tvec.reshape(3, 1), useExtrinsicGuess=guess,
                    iterationsCount=cfg.ransac_iterations, reprojectionError=cfg.ransac_px, confidence=0.99,
                    flags=cv2.SOLVEPNP_ITERATIVE if guess else cv2.SOLVEPNP_EPNP)
            except cv2.error:
                ok, inl = False, None
            if not ok or inl is None or len(inl) < cfg.min_points:
                continue
            inl = inl.reshape(-1)
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
            n = int((np.linalg.norm(_project(obj, rvec, tvec, K) - img, axis=1) <= cfg.ransac_px).sum())
            if best is None or n > best[0]:
                best = (n, rvec, tvec)
            if n >= cfg.min_inlier_fraction * obj.shape[0]:
                break
        return None if best is None else (best[1], best[2])


class RigidSupportTracker(LucasKanadeTracker):
    """Embedded tracker: OpenCV LK on rigid support points, each object's motion fitted per frame by
    RANSAC PnP on the observation's depth (not CoTracker3). See the module docstring."""

    name = "embedded:opencv-lk+rigid-support-pnp+dense-check"

    def __init__(self, config: RigidSupportConfig = RigidSupportConfig()):
        super().__init__(config.lk)
        if config.min_points < 4:
            raise ValueError(f"RigidSupportConfig.min_points: expected >= 4 (PnP), got {config.min_points}.")
        self.rigid = config

    def _image(self, frame: np.ndarray) -> np.ndarray:
        """LK runs on rg chromaticity beside grey levels (weighted by `grey_weight`): a shadow or the
        gripper's shading sweeping over an object changes its brightness more than its colour."""
        f = np.asarray(frame, dtype=np.float32)
        s = cv2.add(cv2.add(f[..., 0], f[..., 1]), f[..., 2] + 30.0)
        r = cv2.divide(f[..., 0], s, scale=300.0)
        g = cv2.divide(f[..., 1], s, scale=300.0)
        grey = (s - 30.0) * (self.rigid.grey_weight / 3.0)
        return cv2.merge([r, g, grey]).clip(0, 255).astype(np.uint8)

    def track(self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext | None = None, *,
              support_mask: np.ndarray | None = None, observation: Observation | None = None) -> Track2D:
        """Track `query_uv` (K, 2) from frame 0; with `support_mask` and `observation` (its depth and
        camera) every instance's motion carries its keypoints, else this is the LK tracker."""
        q = np.asarray(query_uv, dtype=np.float64)
        if support_mask is None or observation is None:
            tr = LucasKanadeTracker(self.config).track(rollout, query_uv, ctx, support_mask=support_mask)
            return Track2D(rollout=tr.rollout, uv=tr.uv, visible=tr.visible, fb_error=tr.fb_error, backend=self.name)
        frames = np.asarray(rollout.frames)
        state: dict[str, _Fit] = {}

        def hook(t, frame, images, uv, visible, fb_error, groups):
            if "fit" not in state:
                state["fit"] = _Fit(self.rigid, frames[0], uv[0], groups, observation, frames.shape[0])
            state["fit"](t, frame, images, uv, visible, fb_error)

        uv, visible, fb_error, groups = self._track_points(rollout, q, ctx, support_mask, hook=hook)
        Kq = q.shape[0]
        fit = state.get("fit")
        kuv, kvis, kfb = uv[:, :Kq].copy(), visible[:, :Kq].copy(), fb_error[:, :Kq].copy()
        if fit is not None:
            self._place_keypoints(fit, frames, kuv, kvis, kfb, uv)
        support = slice(Kq, None)
        return Track2D(rollout=rollout.index, uv=kuv, visible=kvis, fb_error=kfb, backend=self.name,
                       support_uv=uv[:, support].astype(np.float32),
                       support_visible=(visible[:, support] & fit.inlier[:, support]) if fit is not None
                       else visible[:, support].copy(),
                       support_instance=groups[support].astype(np.int32),
                       support_motion=fit.motions(np.unique(groups[support][groups[support] != 0]))
                       if fit is not None and self.rigid.report_motion else None)

    def _place_keypoints(self, fit: _Fit, frames: np.ndarray, uv: np.ndarray, visible: np.ndarray,
                         fb: np.ndarray, all_uv: np.ndarray) -> None:
        """Keypoints off their object's fitted motion, or lost, are placed by it (in place)."""
        Kq = uv.shape[1]
        cfg = self.rigid
        for j, m in enumerate(fit.instances):
            ks = np.flatnonzero((fit.groups[:Kq] == m) & np.isfinite(fit.X0[:Kq]).all(axis=1))
            if ks.size == 0:
                continue
            members = fit.members[m]
            # Each keypoint's support neighbourhood (frame-0 distance): a keypoint whose neighbours
            # are mostly gone from sight is covered, whatever its own colour says.
            sup = members[members >= Kq]
            d0 = np.linalg.norm(all_uv[0, ks][:, None, :] - all_uv[0, sup][None, :, :], axis=2)
            near = d0 <= cfg.neighbour_px
            for t in np.flatnonzero(fit.ok[1:, j]) + 1:  # frame 0 is the fit's reference
                pred = _project(fit.X0[ks], fit.rvec[t, j], fit.tvec[t, j], fit.K)
                agree = visible[t, ks] & (np.linalg.norm(uv[t, ks] - pred, axis=1) <= cfg.agree_px)
                # The motion places a keypoint it interpolates, not one far outside the points that
                # fixed it (a rotation fitted on a small patch is poorly known away from it).
                inl = all_uv[t, members[fit.inlier[t, members]]]
                if inl.shape[0] >= 3:
                    lo, hi = inl.min(axis=0) - cfg.extent_px, inl.max(axis=0) + cfg.extent_px
                    inside = ((pred >= lo) & (pred <= hi)).all(axis=1)
                else:  # fitted on the object's own pixels (the dense check), not on its points
                    inside = np.ones(ks.size, dtype=bool)
                agree |= ~inside & visible[t, ks]
                move = ks[~agree]
                if move.size:
                    pm = pred[~agree]
                    uv[t, move] = pm
                    shown = _shows(frames[t], pm, fit.ref[move], cfg.chroma_tol)
                    visible[t, move] = shown
                    fb[t, move] = np.where(shown, 0.0, np.nan)
                n_near = near.sum(axis=1)
                seen_near = (near & fit.inlier[t, sup][None, :]).sum(axis=1)
                hidden = ks[(n_near >= 3) & (seen_near < cfg.neighbour_seen_fraction * n_near)]
                visible[t, hidden] = False
                fb[t, hidden] = np.nan


FORMER_NAME = "embedded:opencv-lk+rigid-support-pnp"


def former_tracker() -> RigidSupportTracker:
    """The embedded tracker as it was before the dense check: the PnP fit alone, and no motions
    reported (lifting then fits each object in 3D). A session tracked with it keeps it."""
    tracker = RigidSupportTracker(RigidSupportConfig(photometric=None, report_motion=False))
    tracker.name = FORMER_NAME
    return tracker
