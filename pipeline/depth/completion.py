"""Track completion: what a keypoint that is no longer seen is doing, after lifting.

A keypoint can stop being seen because something passed in front of it (occluded: it keeps moving
with the visible keypoints of its own object, the rigid assumption retargeting makes anyway), or
because the surface it sat on is gone (vanished: the calibrated depth at its last image position now
reads *farther* than the keypoint was, so the camera sees through where it used to be; the keypoint
takes the depth that is seen, which is how an object that disappears from a generated video shows up
in 3D). A keypoint lost under something nearer (a hand coming down on it) is covered: it is held, and
seeing through its old pixel later (the hand carried it away) does not make it vanished until it is
seen again.
"""

from __future__ import annotations

import numpy as np

from pipeline.core.types import Camera, Track2D, Track3D
from pipeline.retarget.rigid import kabsch

SEEN, OCCLUDED, VANISHED, HELD = 0, 1, 2, 3  # what Track3D.fill records per (t, k)


def _depth_at(depth: np.ndarray, uv: np.ndarray, r: int = 2) -> float:
    """Median of the valid depth values in a (2r+1)^2 window around uv; 0 if none."""
    h, w = depth.shape
    u, v = int(round(float(uv[0]))), int(round(float(uv[1])))
    if not (0 <= u < w and 0 <= v < h):
        return 0.0
    win = depth[max(v - r, 0) : v + r + 1, max(u - r, 0) : u + r + 1]
    vals = win[np.isfinite(win) & (win > 0)]
    return float(np.median(vals)) if vals.size else 0.0


def complete_tracks(
    track3d: Track3D,
    track2d: Track2D,
    depth_frames: np.ndarray,
    instance_ids: np.ndarray,
    camera: Camera,
    *,
    see_through_margin: float = 0.015,
) -> Track3D:
    """Fill the invisible keypoints of a lifted track (see the module docstring).

    Args:
        track3d: lifted track; xyz is nan where not valid.
        track2d: the 2D track it was lifted from (for the last seen pixel of each keypoint).
        depth_frames: (T, H, W) calibrated depth in metres.
        instance_ids: (K,) object of each keypoint.
        camera: the rollout's camera (the observation's).
        see_through_margin: metres the seen depth must exceed the keypoint's depth to call it vanished.

    Returns:
        A Track3D whose xyz is finite everywhere it can be and whose `fill` says how each value came.
    """
    xyz = np.array(track3d.xyz, dtype=np.float64, copy=True)
    T, K, _ = xyz.shape
    if depth_frames.shape[0] != T:
        raise ValueError(f"depth_frames: expected {T} frames, got {depth_frames.shape[0]}")
    valid = np.asarray(track3d.valid, dtype=bool) & np.isfinite(xyz).all(axis=2)
    fill = np.where(valid, SEEN, HELD).astype(np.int8)
    T_cam_world = np.linalg.inv(camera.T_world_cam)
    K_cam = camera.K
    ids = np.asarray(instance_ids)
    # Reference position of each keypoint: its first valid lift.
    ref = np.full((K, 3), np.nan)
    for k in range(K):
        first = np.flatnonzero(valid[:, k])
        if first.size:
            ref[k] = xyz[first[0], k]
    last_xyz = ref.copy()
    last_uv = np.array(track2d.uv[0], dtype=np.float64)
    covered = np.zeros(K, dtype=bool)  # lost under something in front of it, not seen since
    for t in range(T):
        for k in np.flatnonzero(valid[t]):
            last_xyz[k] = xyz[t, k]
            last_uv[k] = track2d.uv[t, k]
            covered[k] = False
        for obj in np.unique(ids):
            group = np.flatnonzero(ids == obj)
            seen = group[valid[t, group] & np.isfinite(ref[group]).all(axis=1)]
            for k in group[~valid[t, group]]:
                if not np.isfinite(last_xyz[k]).all():
                    continue
                if seen.size >= 3:
                    T_fit, _ = kabsch(ref[seen], xyz[t, seen])
                    xyz[t, k] = T_fit[:3, :3] @ ref[k] + T_fit[:3, 3]
                    fill[t, k] = OCCLUDED
                    continue
                if seen.size >= 1:
                    xyz[t, k] = ref[k] + (xyz[t, seen] - ref[seen]).mean(axis=0)
                    fill[t, k] = OCCLUDED
                    continue
                # Nothing of its object is seen: has it been covered, or is it gone?
                p_cam = T_cam_world[:3, :3] @ last_xyz[k] + T_cam_world[:3, 3]
                z_seen = _depth_at(depth_frames[t], last_uv[k])
                if z_seen > 0 and z_seen < p_cam[2] - see_through_margin:
                    covered[k] = True
                # A keypoint that went under an occluder (the hand that grasps it) may be carried
                # away under it: seeing through its old pixel later is no proof that it is gone.
                if not covered[k] and z_seen > 0 and z_seen > p_cam[2] + see_through_margin:
                    u, v = last_uv[k]
                    ray = np.linalg.solve(K_cam, np.array([u, v, 1.0]))
                    xyz[t, k] = camera.T_world_cam[:3, :3] @ (ray * z_seen) + camera.T_world_cam[:3, 3]
                    fill[t, k] = VANISHED
                else:
                    xyz[t, k] = last_xyz[k]
                    fill[t, k] = HELD
    return Track3D(
        rollout=track3d.rollout,
        xyz=xyz,
        valid=np.asarray(track3d.valid, dtype=bool),
        depth_fit=track3d.depth_fit,
        backend=track3d.backend,
        fill=fill,
    )
