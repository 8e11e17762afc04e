"""Keypoint proposal on instance masks and the numbered image the VLM sees (paper Sec. III-A).

Per instance mask: a few interior samples (deterministic k-means on the eroded mask, seeded by
farthest-point sampling from the most interior pixel) and the geometric extrema (top-, bottom-,
left-, right-most), de-duplicated; each back-projected with a robust depth. Keypoints are numbered
left to right (by u) like ReKep.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Keypoints, Observation
from pipeline.depth.lifting import backproject

BACKEND = "embedded:mask-proposal"


@dataclass(frozen=True)
class KeypointConfig:
    """How keypoints are proposed on each instance mask."""

    interior_per_mask: int = 2  # interior samples per mask
    extrema: bool = True  # add top-, bottom-, left-, right-most pixels of the mask
    erode_px: int = 3  # interior samples come from the mask eroded by this much (if anything is left)
    extremum_inset_px: int = 2  # extrema are taken on the mask eroded by this much
    min_separation_px: float = 8.0  # keypoints of one mask closer than this are merged (the first kept)
    min_mask_px: int = 40  # masks with fewer pixels are skipped
    max_keypoints: int = 24  # at most this many in all (interior samples first, round-robin over masks)
    depth_window: int = 5  # side of the window whose median valid mask depth is used


def propose_keypoints(
    obs: Observation, config: KeypointConfig = KeypointConfig(), ctx: StageContext | None = None
) -> Keypoints:
    """Propose keypoints on every instance mask of `obs` (ids != 0).

    Keypoints with no valid depth on their mask near them are dropped. Returns them numbered left to
    right, with the annotated image and the pairs whose labels crowd each other.
    """
    ctx = ctx or StageContext()
    masks = np.asarray(obs.instance_masks)
    depth = np.asarray(obs.depth)
    H, W = obs.rgb.shape[:2]
    if masks.shape != (H, W):
        raise ValueError(f"propose_keypoints: obs.instance_masks should have shape ({H}, {W}), got {masks.shape}.")
    if depth.shape != (H, W):
        raise ValueError(f"propose_keypoints: obs.depth should have shape ({H}, {W}), got {depth.shape}.")
    if config.interior_per_mask < 0 or config.max_keypoints < 0:
        raise ValueError("KeypointConfig: interior_per_mask and max_keypoints should be >= 0.")
    ids = [int(i) for i in np.unique(masks) if i != 0]
    # (priority, instance id, u, v, kind, z)
    cands: list[tuple[int, int, float, float, str, float]] = []
    for n, iid in enumerate(ids):
        ctx.check()
        mask = masks == iid
        if mask.sum() < config.min_mask_px:
            continue
        kept: list[tuple[float, float, str]] = []
        pts = [(u, v, "interior") for u, v in _interior_samples(mask, config.interior_per_mask, config.erode_px)]
        if config.extrema:
            # Extrema of the slightly eroded mask: a keypoint exactly on the silhouette samples the
            # background's depth as often as the object's once the video moves it.
            inner = mask
            if config.extremum_inset_px > 0:
                k = 2 * config.extremum_inset_px + 1
                er = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
                inner = er if er.sum() >= 4 else mask
            pts += [(u, v, "extremum") for u, v in _extrema(inner)]
        for u, v, kind in pts:
            if all(np.hypot(u - ku, v - kv) >= config.min_separation_px for ku, kv, _ in kept):
                kept.append((u, v, kind))
        for rank, (u, v, kind) in enumerate(kept):
            z = robust_depth(depth, mask, u, v, config.depth_window)
            if np.isfinite(z):
                cands.append((rank, iid, u, v, kind, z))
        ctx.progress((n + 1) / max(len(ids), 1), f"keypoints: mask {n + 1}/{len(ids)}")
    cands.sort(key=lambda c: (c[0], c[1]))
    cands = cands[: config.max_keypoints]
    cands.sort(key=lambda c: (c[2], c[3]))
    uv = np.array([[c[2], c[3]] for c in cands], dtype=np.float64).reshape(-1, 2)
    z = np.array([c[5] for c in cands], dtype=np.float64)
    xyz = backproject(uv, z, obs.camera) if len(cands) else np.zeros((0, 3))
    annotated, crowded = annotate_keypoints(obs.rgb, uv)
    return Keypoints(
        uv=uv,
        xyz=xyz,
        instance_ids=np.array([c[1] for c in cands], dtype=np.int32),
        object_names=tuple(obs.instance_names.get(c[1], f"object_{c[1]}") for c in cands),
        kinds=tuple(c[4] for c in cands),
        annotated_rgb=annotated,
        crowded=crowded,
        backend=BACKEND,
    )


def _interior_samples(mask: np.ndarray, k: int, erode_px: int) -> list[tuple[float, float]]:
    """k deterministic, well-spread interior pixels of `mask` as (u, v)."""
    if k <= 0:
        return []
    m8 = mask.astype(np.uint8)
    if erode_px > 0:
        er = cv2.erode(m8, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
        if er.any():
            m8 = er
    dist = cv2.distanceTransform(m8, cv2.DIST_L2, 5)
    vs, us = np.nonzero(m8)
    P = np.stack([us, vs], axis=1).astype(np.float64)
    first = int(np.argmax(dist[vs, us]))
    if k == 1:
        return [(float(P[first, 0]), float(P[first, 1]))]
    centres = [P[first]]
    d2 = np.sum((P - P[first]) ** 2, axis=1)
    for _ in range(1, min(k, len(P))):
        j = int(np.argmax(d2))
        centres.append(P[j])
        d2 = np.minimum(d2, np.sum((P - P[j]) ** 2, axis=1))
    C = np.array(centres)
    for _ in range(10):
        lab = np.argmin(((P[:, None, :] - C[None]) ** 2).sum(-1), axis=1)
        C_new = np.array([P[lab == c].mean(axis=0) if np.any(lab == c) else C[c] for c in range(len(C))])
        if np.allclose(C_new, C):
            break
        C = C_new
    # Snap each centre onto the mask (a centroid of a non-convex region may fall outside it).
    out = []
    for c in C:
        j = int(np.argmin(np.sum((P - c) ** 2, axis=1)))
        out.append((float(P[j, 0]), float(P[j, 1])))
    return out


def _extrema(mask: np.ndarray) -> list[tuple[float, float]]:
    """Top-, bottom-, left- and right-most pixels of `mask` as (u, v); ties take the middle one."""
    vs, us = np.nonzero(mask)
    out = []
    for coord, other, pick in ((vs, us, np.min), (vs, us, np.max), (us, vs, np.min), (us, vs, np.max)):
        e = pick(coord)
        tied = np.sort(other[coord == e])
        mid = float(tied[len(tied) // 2])
        out.append((mid, float(e)) if coord is vs else (float(e), mid))
    return out


def robust_depth(depth: np.ndarray, mask: np.ndarray, u: float, v: float, window: int) -> float:
    """Median of valid depth on `mask` in a window around (u, v); widened up to 4x if empty."""
    H, W = depth.shape
    ui, vi = int(round(u)), int(round(v))
    for scale in (1, 2, 4):
        r = max(window // 2, 0) * scale + (scale - 1)
        sl = (slice(max(vi - r, 0), min(vi + r + 1, H)), slice(max(ui - r, 0), min(ui + r + 1, W)))
        d = depth[sl]
        good = mask[sl] & np.isfinite(d) & (d > 0)
        if good.any():
            return float(np.median(d[good]))
    return float("nan")


def _label_boxes(uv: np.ndarray, H: int, W: int) -> tuple[list[tuple[int, int, int, int]], float, int]:
    """The drawn label box (x0, y0, x1, y1) of each keypoint, the font scale and thickness."""
    scale = max(0.35, min(H, W) / 600.0)
    thick = 1 if scale < 0.6 else 2
    pad = 2
    boxes = []
    for i, (u, v) in enumerate(uv):
        (tw, th), base = cv2.getTextSize(str(i), cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        bw, bh = tw + 2 * pad, th + base + 2 * pad
        x0 = int(round(u - bw / 2))
        y0 = int(round(v - bh / 2))
        x0 = min(max(x0, 0), max(W - bw, 0))
        y0 = min(max(y0, 0), max(H - bh, 0))
        boxes.append((x0, y0, x0 + bw, y0 + bh))
    return boxes, scale, thick


def annotate_keypoints(
    rgb: np.ndarray, uv: np.ndarray, *, near_px: int = 2
) -> tuple[np.ndarray, tuple[tuple[int, int], ...]]:
    """Draw each keypoint's index as the VLM sees it, and flag crowded labels.

    Each label is a white box with a black border and a red number (OpenCV Hershey simplex), centred
    on the keypoint and kept inside the image. Two labels are crowded (the paper's "numbered
    keypoint labels spatially proximate or overlapping" failure mode) when their boxes overlap or
    are less than `near_px` pixels apart.

    Args:
        rgb: (H, W, 3) uint8 image.
        uv: (K, 2) pixel positions; label i is drawn for row i.

    Returns:
        The annotated copy (H, W, 3) uint8 and the crowded pairs (i, j), i < j, sorted.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"annotate_keypoints: rgb should be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}.")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.size == 0:
        uv = uv.reshape(0, 2)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"annotate_keypoints: uv should have shape (K, 2), got {uv.shape}.")
    H, W = rgb.shape[:2]
    out = np.ascontiguousarray(rgb.copy())
    boxes, scale, thick = _label_boxes(uv, H, W)
    for i, (x0, y0, x1, y1) in enumerate(boxes):
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), thickness=-1)
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (0, 0, 0), thickness=1)
        (tw, th), base = cv2.getTextSize(str(i), cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        org = (x0 + (x1 - x0 - tw) // 2, y0 + (y1 - y0 + th) // 2 - 1)
        cv2.putText(out, str(i), org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 0, 0), thick, cv2.LINE_AA)
    crowded = []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i], boxes[j]
            gap_x = max(a[0] - b[2], b[0] - a[2], 0)
            gap_y = max(a[1] - b[3], b[1] - a[3], 0)
            if max(gap_x, gap_y) < near_px:
                crowded.append((i, j))
    return out, tuple(crowded)
