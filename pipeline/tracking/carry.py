"""A covered object carried off unseen: its pose moved by what covers it (the rigid tracker's carrier).

When the gripper closes over a small block and lifts it, the block's own points are hidden and its
last pose, where it stood, shows the table it left. What covers its footprint, the gripper's
fingers and the strip of the block still seen, moves as one with it. `carried_pose` follows that
footprint by LK from frame t-1 to t and moves the pose by its image motion at the object's range.

It is off by default (`RigidSupportConfig.carry`): the image motion fixes no range, and a block
lifted towards the camera lifts 2-12 cm off in 3D (measured in `rigid.py`'s config comment).
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.tracking.embedded import lk_step
from pipeline.tracking.photometric import ObjectModel
from pipeline.tracking.photometric import project_points as _project


def carried_pose(model: ObjectModel, rvec: np.ndarray, tvec: np.ndarray, centre: np.ndarray, image_prev: np.ndarray,
                 image_next: np.ndarray, K: np.ndarray, cfg) -> tuple[np.ndarray, np.ndarray] | None:
    """The pose (rvec, tvec) of frame t-1 moved by the image motion of the object's footprint, or None.

    Args:
        model: the object's frame-0 pixels (`photometric.object_model`).
        rvec, tvec: its camera-frame motion from frame 0 at t-1.
        centre: (3,) its frame-0 centre, camera frame (the range the image motion is scaled at).
        image_prev, image_next: the tracker's LK images of frames t-1 and t.
        K: (3, 3) intrinsics.
        cfg: `RigidSupportConfig` (its `carry_*` fields and `photometric.match_tol`).

    The footprint is the object's pixels under the pose of t-1, less those that show what it stood on
    at frame 0 (its own visible pixels and the occluder over it stay). Where they move as one by more
    than `carry_min_px`, and the object's own pixels among them go along, that motion is the object's.
    A still occluder (the object vanished under it), a footprint that does not move as one, or own
    pixels that stay behind give None.
    """
    tol = cfg.photometric.match_tol
    uv = _project(model.X, rvec, tvec, K)
    prev = np.asarray(image_prev, dtype=np.float32)
    H, W = prev.shape[:2]
    inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    if model.around.shape[1] == 0 or inside.sum() < cfg.carry_min_points:
        return None
    k = np.flatnonzero(inside)
    val = prev[np.rint(uv[k, 1]).astype(int), np.rint(uv[k, 0]).astype(int)]
    table = np.abs(val[:, None, :] - model.around[k]).mean(axis=2).min(axis=1) <= tol
    own = np.abs(val - model.colour[k]).mean(axis=1) <= tol
    keep = ~table | own
    k, own = k[keep], own[keep]
    if k.size < cfg.carry_min_points:
        return None
    pick = np.linspace(0, k.size - 1, min(cfg.carry_points, k.size)).astype(int)
    k, own = k[pick], own[pick]
    p1, ok, _ = lk_step(image_prev, image_next, uv[k], cfg.carry_lk)
    if ok.sum() < cfg.carry_min_points:
        return None
    d = p1[ok] - uv[k[ok]]
    med = np.median(d, axis=0)
    agree = np.linalg.norm(d - med, axis=1) <= cfg.carry_agree_px
    if agree.mean() < cfg.carry_agree_fraction or np.linalg.norm(med) < cfg.carry_min_px:
        return None
    seen = own[ok]
    if seen.sum() >= 3 and np.linalg.norm(np.median(d[seen], axis=0) - med) > cfg.carry_agree_px:
        return None  # the object's own pixels there stay behind: it is not carried
    med = np.mean(d[agree], axis=0)
    R, _ = cv2.Rodrigues(np.reshape(rvec, 3).astype(np.float64))
    z = float((R @ np.asarray(centre, dtype=np.float64) + np.reshape(tvec, 3))[2])
    shift = np.array([med[0] * z / K[0, 0], med[1] * z / K[1, 1], 0.0])
    return np.reshape(rvec, 3).astype(np.float64).copy(), np.reshape(tvec, 3) + shift
