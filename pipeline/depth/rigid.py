"""Rigid lifting: every object's motion fitted in 3D from its lifted support points, per frame.

A keypoint lifted alone reads the depth of one small window: on a 20-pixel object that window
straddles the object's edge (the depth model blurs it into the table behind), and the gripper
covers the carried object. A tracker that follows support points on each instance
(`Track2D.support_*`, e.g. `pipeline.tracking.rigid`) gives many more pixels on the same object:
lifted with the calibrated video depth they fix, frame by frame and from that frame's evidence only,
the object's rigid motion (RANSAC over Kabsch fits of point triples, refined on the inliers). Where
the tracker reports its own fit of the object's motion (`Track2D.support_motion`, reasoned over
occlusion in the image), that motion is carried instead, its range along the viewing ray, which
the image fixes least, corrected by the depth of the support points seen on the object. Each
keypoint of an object with a fit is then carried from its observed 3D position (`Keypoints.xyz`).
It counts as seen where its track is visible and the depth at its pixel is not nearer than it by
more than a margin (something covers it); otherwise it is occluded and still placed by its object.
Where the fit fails (few support points seen, or too few move rigidly: a deforming object, one that
vanishes) the keypoints are lifted alone and completed as before (`completion.py`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.types import Camera, Track2D, Track3D
from pipeline.depth.completion import HELD, OCCLUDED, SEEN, VANISHED
from pipeline.depth.lifting import backproject, project, sample_depth
from pipeline.retarget.rigid import kabsch


@dataclass(frozen=True)
class RigidLiftConfig:
    """The per-frame 3D rigid fit of each instance's lifted support points."""

    min_points: int = 6  # fewer lifted support points than this: no fit in that frame
    inlier_m: float = 0.006  # a support point within this of the fitted motion is an inlier
    min_inlier_fraction: float = 0.6  # fewer inliers than this among the lifted points: no fit
    iterations: int = 40  # RANSAC triples
    cover_margin_m: float = 0.015  # depth this much nearer than a keypoint at its pixel covers it
    window: int = 3  # depth window of a support point
    prefer_lifted_m: float = 0.015  # a 3D fit of the lifted points this close to the tracker's motion is kept
    ray_agree_m: float = 0.016  # the width of the cluster of lifted depth offsets that corrects a tracked range
    seed: int = 0


@dataclass(frozen=True)
class RigidFits:
    """Per frame and instance: the fitted motion (4x4, from frame 0) where a fit was found."""

    instances: np.ndarray  # (M,) instance ids
    transforms: np.ndarray  # (T, M, 4, 4) float64 world motion from frame 0 (identity where none)
    ok: np.ndarray  # (T, M) bool
    inlier_fraction: np.ndarray  # (T, M) float64 (nan where no fit was tried)


def _ransac_kabsch(A: np.ndarray, B: np.ndarray, cfg: RigidLiftConfig, rng: np.random.Generator):
    """Robust rigid B ~ R A + t: (4x4, inlier mask) or None."""
    n = A.shape[0]
    T, _ = kabsch(A, B)  # most frames: (nearly) every point moves with its object, no sampling needed
    best = np.linalg.norm(A @ T[:3, :3].T + T[:3, 3] - B, axis=1) <= cfg.inlier_m
    for _ in range(0 if best.mean() >= 0.9 else cfg.iterations):
        s = rng.choice(n, 3, replace=False)
        T, _ = kabsch(A[s], B[s])
        r = np.linalg.norm(A @ T[:3, :3].T + T[:3, 3] - B, axis=1)
        inl = r <= cfg.inlier_m
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return None
    for _ in range(2):
        T, _ = kabsch(A[best], B[best])
        r = np.linalg.norm(A @ T[:3, :3].T + T[:3, 3] - B, axis=1)
        best = r <= cfg.inlier_m
        if best.sum() < 3:
            return None
    return T, best


def fit_rigid_motions(track2d: Track2D, depth_m: np.ndarray, obs_depth: np.ndarray, obs_masks: np.ndarray,
                      camera: Camera, cfg: RigidLiftConfig = RigidLiftConfig()) -> RigidFits | None:
    """Every instance's motion per frame from its support points (None without support tracks).

    Frame-0 positions come from the observation's depth on each point's own instance; frame t's
    from the calibrated depth `depth_m` (T, H, W) at the tracked pixels where the point is visible.
    """
    if track2d.support_uv is None or track2d.support_visible is None or track2d.support_instance is None:
        return None
    suv = np.asarray(track2d.support_uv, dtype=np.float64)
    svis = np.asarray(track2d.support_visible, dtype=bool)
    sid = np.asarray(track2d.support_instance)
    T, S = svis.shape
    if S == 0:
        return None
    H, W = obs_depth.shape
    u0 = np.clip(np.rint(suv[0, :, 0]).astype(int), 0, W - 1)
    v0 = np.clip(np.rint(suv[0, :, 1]).astype(int), 0, H - 1)
    z0 = sample_depth(np.asarray(obs_depth)[None], suv[:1], window=cfg.window)[0]
    z0 = np.where(obs_masks[v0, u0] == sid, z0, np.nan)
    X0 = backproject(suv[0], z0, camera)
    zt = sample_depth(depth_m, suv, window=cfg.window)
    ids = np.array(sorted(int(i) for i in np.unique(sid) if i != 0))
    M = ids.size
    transforms = np.tile(np.eye(4), (T, M, 1, 1))
    ok = np.zeros((T, M), dtype=bool)
    ok[0] = True
    frac = np.full((T, M), np.nan)
    rng = np.random.default_rng(cfg.seed)
    for t in range(1, T):
        Xt = backproject(suv[t], np.where(svis[t], zt[t], np.nan), camera)
        for j, m in enumerate(ids):
            sel = np.flatnonzero((sid == m) & np.isfinite(X0).all(axis=1) & np.isfinite(Xt).all(axis=1))
            if sel.size < cfg.min_points:
                continue
            got = _ransac_kabsch(X0[sel], Xt[sel], cfg, rng)
            if got is None:
                continue
            Tm, inl = got
            frac[t, j] = float(inl.mean())
            if inl.sum() >= cfg.min_points and inl.mean() >= cfg.min_inlier_fraction:
                transforms[t, j], ok[t, j] = Tm, True
    motion = track2d.support_motion
    if motion is not None and np.shape(motion) == (T, M, 4, 4):
        _tracker_motions(np.asarray(motion, dtype=np.float64), svis, sid, ids, X0, zt, camera, cfg, transforms, ok)
    return RigidFits(instances=ids, transforms=transforms, ok=ok, inlier_fraction=frac)


def _range_offset(dz: np.ndarray, cfg: RigidLiftConfig) -> tuple[float, float]:
    """The depth offset of an object's surface from the lifted offsets `dz` of its support points,
    and the fraction that agree with it (nan: no cluster).

    The offsets form clusters (modes found by a median shift within `ray_agree_m` / 2): the
    object's surface, whatever covers part of it (nearer), and the table behind its blurred edges
    (farther). Of the clusters holding at least a quarter of the points, the one nearest the
    tracker's own range (offset 0) is the surface: the median of all would be dragged by the
    others, and neither the nearest nor the farthest cluster is the object every time."""
    d = np.sort(dz[np.isfinite(dz)])
    w = cfg.ray_agree_m / 2
    need = max(4, int(np.ceil(0.25 * d.size)))
    modes: list[float] = []
    for c in d:
        for _ in range(20):
            nxt = float(np.median(d[np.abs(d - c) <= w]))
            if abs(nxt - c) < 1e-5:
                break
            c = nxt
        if (np.abs(d - c) <= w).sum() >= need and all(abs(c - m) > w / 2 for m in modes):
            modes.append(c)
    if not modes:
        return float("nan"), 0.0
    c = min(modes, key=abs)
    win = d[np.abs(d - c) <= w]
    return float(np.median(win)), float(win.size / d.size)


def _tracker_motions(motion, svis, sid, ids, X0, zt, camera: Camera, cfg: RigidLiftConfig, transforms, ok) -> None:
    """Where the tracker fitted an instance's motion (its own pixels and support points against
    the observation's geometry, occlusion reasoned over in the image), that motion is the one
    carried, in place of the fit of the lifted points, which an occluder's depth drags. The video
    depth fixes what the image knows least: the object's range along its viewing ray, corrected by
    the depth offset of the lifted support points that agree with it (`_range_offset`) where at
    least `min_points` of them are seen. A fit of the lifted points within `prefer_lifted_m` of it
    is kept instead. (Interpolating the offset over the frames where fewer are
    seen was measured and made the demo's carried block worse: the image's range error jumps.)"""
    T_wc = np.asarray(camera.T_world_cam, dtype=np.float64)
    T_cw = np.linalg.inv(T_wc)
    X0c = X0 @ T_cw[:3, :3].T + T_cw[:3, 3]
    own = [np.flatnonzero((sid == m) & np.isfinite(X0).all(axis=1)) for m in ids]
    for t in range(1, motion.shape[0]):
        for j in range(len(ids)):
            Mc = motion[t, j]
            if not np.isfinite(Mc).all():
                continue
            Mc = Mc.copy()
            sel = own[j][svis[t, own[j]] & np.isfinite(zt[t, own[j]])]
            if sel.size >= cfg.min_points:
                P = X0c[sel] @ Mc[:3, :3].T + Mc[:3, 3]
                shift, _ = _range_offset(zt[t, sel] - P[:, 2], cfg)
                if np.isfinite(shift):
                    c = P.mean(axis=0)
                    ray = c / np.linalg.norm(c)
                    Mc[:3, 3] += ray * (shift / ray[2])
            Tw = T_wc @ Mc @ T_cw
            if ok[t, j] and own[j].size:
                # The lifted points' own fit, where it moves the object as the tracker does, is
                # kept: it reads the depth of every point (an elongated object's tilt, which its
                # pixels fix less well); where they part, an occluder dragged it.
                P0 = X0[own[j]]
                A, B = P0 @ transforms[t, j, :3, :3].T + transforms[t, j, :3, 3], P0 @ Tw[:3, :3].T + Tw[:3, 3]
                if np.linalg.norm(A - B, axis=1).max() <= cfg.prefer_lifted_m:
                    continue
            transforms[t, j] = Tw
            ok[t, j] = True


def carry_keypoints(track3d: Track3D, track2d: Track2D, fits: RigidFits, keypoints_xyz: np.ndarray,
                    instance_ids: np.ndarray, depth_m: np.ndarray, camera: Camera,
                    cfg: RigidLiftConfig = RigidLiftConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keypoints of every instance with a fit at t, carried from their observed 3D position.

    Returns xyz (T, K, 3) (the lifted track's elsewhere), carried (T, K) bool and seen (T, K) bool
    (carried, its 2D track visible and nothing nearer at its pixel)."""
    xyz = np.array(track3d.xyz, dtype=np.float64, copy=True)
    T, K, _ = xyz.shape
    carried = np.zeros((T, K), dtype=bool)
    seen = np.zeros((T, K), dtype=bool)
    X0 = np.asarray(keypoints_xyz, dtype=np.float64)
    ids = np.asarray(instance_ids)
    vis2d = np.asarray(track2d.visible, dtype=bool)
    for j, m in enumerate(fits.instances):
        ks = np.flatnonzero((ids == m) & np.isfinite(X0).all(axis=1))
        if ks.size == 0:
            continue
        for t in np.flatnonzero(fits.ok[:, j]):
            Tm = fits.transforms[t, j]
            p = X0[ks] @ Tm[:3, :3].T + Tm[:3, 3]
            uv, z = project(p, camera)
            seen_z = sample_depth(depth_m[t:t + 1], uv[None], window=3)[0]
            covered = np.isfinite(seen_z) & (seen_z < z - cfg.cover_margin_m)
            xyz[t, ks] = p
            carried[t, ks] = True
            seen[t, ks] = vis2d[t, ks] & ~covered
    return xyz, carried, seen


def lift_rigid(track3d: Track3D, track2d: Track2D, depth_m: np.ndarray, observation_depth: np.ndarray,
               observation_masks: np.ndarray, keypoints_xyz: np.ndarray, instance_ids: np.ndarray,
               camera: Camera, complete, cfg: RigidLiftConfig = RigidLiftConfig()) -> Track3D:
    """Lifted keypoints carried by their objects' fitted motions where there is one, completed by
    `complete(track3d, track2d, depth_m, instance_ids, camera)` elsewhere (which then starts from
    the carried positions: an object that is lost after a fit is held or followed from there)."""
    fits = fit_rigid_motions(track2d, depth_m, observation_depth, observation_masks, camera, cfg)
    if fits is None:
        return complete(track3d, track2d, depth_m, instance_ids, camera)
    xyz, carried, seen = carry_keypoints(track3d, track2d, fits, keypoints_xyz, instance_ids, depth_m, camera, cfg)
    known = np.asarray(track3d.valid, dtype=bool) | carried
    done = complete(Track3D(rollout=track3d.rollout, xyz=np.where(known[..., None], xyz, np.nan), valid=known,
                            depth_fit=track3d.depth_fit, backend=track3d.backend),
                    track2d, depth_m, instance_ids, camera)
    fill = np.array(done.fill, dtype=np.int8, copy=True) if done.fill is not None else np.zeros(carried.shape, np.int8)
    fill[carried] = np.where(seen[carried], SEEN, OCCLUDED)
    out = np.array(done.xyz, dtype=np.float64, copy=True)
    # A keypoint that its object carried while something covered it is covered until it is seen
    # again: seeing through its old pixel then is no proof that it is gone (completion's rule).
    hidden = np.zeros(carried.shape[1], dtype=bool)
    last = np.full((carried.shape[1], 3), np.nan)
    for t in range(carried.shape[0]):
        known_t = carried[t] | np.asarray(track3d.valid[t], dtype=bool)
        hidden = np.where(carried[t], ~seen[t], np.where(known_t, False, hidden))
        gone = hidden & ~known_t & (fill[t] == VANISHED) & np.isfinite(last).all(axis=1)
        out[t, gone] = last[gone]
        fill[t, gone] = HELD
        last = np.where(known_t[:, None], out[t], last)
    valid = np.where(carried, seen, np.asarray(track3d.valid, dtype=bool))
    return Track3D(rollout=track3d.rollout, xyz=out, valid=valid, depth_fit=track3d.depth_fit,
                   backend=track3d.backend, fill=fill)
