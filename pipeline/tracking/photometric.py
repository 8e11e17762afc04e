"""The dense check of a pose hypothesis: what an object's own frame-0 pixels say about it.

Every pixel of an instance's frame-0 mask with a valid observation depth is a 3D point in the
camera frame with a colour. A pose hypothesis (rvec, tvec: camera-frame motion from frame 0) puts
those points at pixels of frame t, where each one shows one of three things:
- its own frame-0 colour (`PoseCheck.matched`): the hypothesis explains it;
- what stood around the object at frame 0, the table (`PoseCheck.revealed`): the object has left
  that place, since what it uncovers by moving is what it stood on;
- something else: an occluder (the gripper, another object put on it).

The rigid tracker (`rigid.py`) uses it to tell a still object from one its support points say
moved. Points on a featureless surface slide with an occluder (a stapler arm pressed over its
base) and fit a motion that the object's pixels contradict; a cube's faces map onto each other by
a quarter turn, which its points cannot tell from no motion.

Measured and left out: a Gauss-Newton refinement of the pose on these colours, for objects whose
points are lost. On the tabletop an evenly coloured object, or a hammer whose handle has the
table's colour, is explained as well by many poses: it drifted (more clean rollouts rejected,
seeds 100: stack 5/8 -> 8/8, place-securely's p95 102 -> 209 px).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PhotometricConfig:
    """The dense check of a pose hypothesis."""

    max_pixels: int = 500  # model pixels per instance (a regular subsample of its mask)
    match_tol: float = 14.0  # a pixel whose colour (the tracker's LK image, 0..255) is this close matches
    ring_px: int = 6  # the width of the ring around the mask whose colours are "what it stood on"


@dataclass
class ObjectModel:
    """An instance's frame-0 pixels as camera-frame points and their colours."""

    X: np.ndarray  # (N, 3) float64 camera-frame points at frame 0
    colour: np.ndarray  # (N, C) float32 colours in the tracker's LK image
    around: np.ndarray  # (N, k, C) float32 per pixel: frame-0 colours of the nearest pixels just outside
    # the object (what it stands on, where it would show first if the object moved)


def object_model(image0: np.ndarray, mask: np.ndarray, depth: np.ndarray, K: np.ndarray,
                 max_pixels: int, others: np.ndarray | None = None, ring_px: int = 6,
                 around_k: int = 12) -> ObjectModel | None:
    """The model of the pixels where `mask` is set and `depth` is valid (None: fewer than 8);
    `around` holds, for each pixel, the `around_k` nearest samples of the ring of `ring_px` outside
    the mask where no other object (`others`) is."""
    m = np.asarray(mask, dtype=bool)
    ring = cv2.dilate(m.astype(np.uint8), np.ones((2 * ring_px + 1,) * 2, np.uint8)).astype(bool) & ~m
    if others is not None:
        ring &= ~np.asarray(others, dtype=bool)
    d = np.asarray(depth, dtype=np.float64)
    # Pixels on the mask's border mix the object's colour with what is behind it.
    inner = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if inner.sum() >= 16:
        m = inner
    vs, us = np.nonzero(m & np.isfinite(d) & (d > 0))
    if us.size < 8:
        return None
    step = max(1, int(np.ceil(us.size / max_pixels)))
    us, vs = us[::step], vs[::step]
    z = d[vs, us]
    y = (vs - K[1, 2]) / K[1, 1]
    x = (us - K[0, 2] - K[0, 1] * y) / K[0, 0]
    X = np.stack([x * z, y * z, z], axis=1)
    img = np.asarray(image0, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    rv, ru = np.nonzero(ring)
    rs = max(1, int(np.ceil(ru.size / 256)))
    rv, ru = rv[::rs], ru[::rs]
    if ru.size:
        d = np.hypot(us[:, None] - ru[None, :], vs[:, None] - rv[None, :])
        near = np.argsort(d, axis=1)[:, :min(around_k, ru.size)]
        around = img[rv[near], ru[near]].astype(np.float32)
    else:
        around = np.zeros((us.size, 0, img.shape[2]), np.float32)
    return ObjectModel(X=X, colour=img[vs, us].astype(np.float32), around=around)


def _bilinear(img: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample (H, W, C) at (N, 2) subpixel positions: (N, C) values, (N,) inside the image."""
    H, W = img.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u = np.clip(np.where(inside, u, 0.0), 0, W - 1.001)
    v = np.clip(np.where(inside, v, 0.0), 0, H - 1.001)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = (u - u0)[:, None], (v - v0)[:, None]
    out = ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1]
           + (1 - a) * b * img[v0 + 1, u0] + a * b * img[v0 + 1, u0 + 1])
    return out, inside


def project_points(X: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) moved by (rvec, tvec) to pixels (N, 2); nan behind the camera."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    P = X @ R.T + np.asarray(tvec, dtype=np.float64).reshape(1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = P @ K.T
        uv = h[:, :2] / h[:, 2:3]
    uv[P[:, 2] <= 1e-6] = np.nan
    return uv


@dataclass(frozen=True)
class PoseCheck:
    """What an object's pixels say about one pose (fractions of the model's pixels; colours 0..255)."""

    matched: float  # show their own frame-0 colour, within the tolerance
    cost: float  # mean colour residual, each capped at the tolerance (outside the image: the tolerance)
    revealed: float  # show what stood around the object at frame 0 instead (nan unless asked for)


def check_pose(model: ObjectModel, image: np.ndarray, rvec, tvec, K: np.ndarray, tol: float,
               revealed: bool = False) -> PoseCheck:
    """The model's pixels under the pose, sampled once from `image` ((H, W, C) float32, the
    tracker's LK image of frame t).

    - `matched`: the pose explains them.
    - `cost`: what the pose leaves unexplained, an occluder's pixels counted at most `tol` each.
    - `revealed` (only when asked, it is the costly one): the pixels that show neither their own
      colour nor an occluder's but what surrounded the object at frame 0. The object has left that
      pose: what covers a still object is something new; what a moving object uncovers is the table.
    """
    uv = project_points(model.X, rvec, tvec, K)
    val, inside = _bilinear(image, uv)
    r = np.abs(val - model.colour).mean(axis=1)
    n = max(model.X.shape[0], 1)
    own = inside & (r <= tol)
    left = float("nan")
    if revealed:
        left = 0.0
        cand = np.flatnonzero(inside & ~own)
        if model.around.shape[1] and cand.size:
            d = np.abs(val[cand][:, None, :] - model.around[cand]).mean(axis=2).min(axis=1)
            left = float((d <= tol).sum() / n)
    return PoseCheck(matched=float(own.sum() / n), cost=float(np.where(inside, np.minimum(r, tol), tol).mean()),
                     revealed=left)
