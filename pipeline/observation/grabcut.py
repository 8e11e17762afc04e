"""Instance masks with no model: OpenCV's GrabCut on the RGB image, prompted by a box and / or points,
then kept to the depth of what it found.

For each `MaskPrompt`:

1. GrabCut starts from the box (or, with points only, a box `POINT_MARGIN_PX` around them): outside
   it is background, inside probably foreground; foreground points are marked certain foreground and
   background points certain background (a disc of `SEED_RADIUS_PX`).
2. The depth step: a plane in (u, v, depth) is fitted to a ring of pixels just outside the box (the
   surface the object stands on), and a pixel of the result within `depth_tol` of it is dropped
   (GrabCut on colour alone takes in the table where it looks like the object; depth tells them
   apart). A flat object (a mark on the table) would lose most of its mask that way: then the step is
   skipped. Pixels without depth keep GrabCut's answer.
3. The connected component holding the most foreground seeds (or the largest one) is the mask.

The score of each mask is the fraction of its box it fills (it orders overlapping masks in
`instance_image`, as SAM's predicted IoU does). The backend name is "opencv:grabcut".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.observation.prompts import MaskPrompt, Segmentation, instance_image, validate_prompt

NAME = "opencv:grabcut"
POINT_MARGIN_PX = 40
SEED_RADIUS_PX = 3


@dataclass(frozen=True)
class GrabCutConfig:
    """GrabCut's iterations and the depth step."""

    iterations: int = 5
    depth_tol: float = 0.003  # metres: a pixel this close to the surface around the box is the surface; <= 0: off


def _rect(prompt: MaskPrompt, h: int, w: int) -> tuple[int, int, int, int]:
    if prompt.box is not None:
        u0, v0, u1, v1 = prompt.box
    else:
        pts = np.asarray(prompt.points, dtype=np.float64).reshape(-1, 2)
        u0, v0 = pts.min(0) - POINT_MARGIN_PX
        u1, v1 = pts.max(0) + POINT_MARGIN_PX
    u0, v0 = int(max(0, np.floor(u0))), int(max(0, np.floor(v0)))
    u1, v1 = int(min(w, np.ceil(u1))), int(min(h, np.ceil(v1)))
    return u0, v0, max(1, u1 - u0), max(1, v1 - v0)


def _component(mask: np.ndarray, seeds: list[tuple[int, int]]) -> np.ndarray:
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask
    counts = np.bincount(lab.ravel(), minlength=n)
    counts[0] = 0
    if seeds:
        hits = np.bincount([lab[v, u] for u, v in seeds if lab[v, u] > 0], minlength=n)
        if hits.any():
            return lab == int(np.argmax(hits))
    return lab == int(np.argmax(counts))


def _off_the_surface(fg: np.ndarray, d: np.ndarray, rect: tuple[int, int, int, int], tol: float) -> np.ndarray:
    """Drop the mask's pixels that lie on the surface around the box (a plane in (u, v, depth) fitted to a
    ring just outside it); keep the mask when that would leave under a third of it (a flat object)."""
    h, w = fg.shape
    u0, v0, rw, rh = rect
    pad = 4
    ring = np.zeros((h, w), bool)
    ring[max(0, v0 - pad):min(h, v0 + rh + pad), max(0, u0 - pad):min(w, u0 + rw + pad)] = True
    ring[v0:v0 + rh, u0:u0 + rw] = False
    ring &= (d > 0) & np.isfinite(d)
    if ring.sum() < 20:
        return fg
    vv, uu = np.nonzero(ring)
    A = np.stack([uu, vv, np.ones_like(uu)], 1).astype(np.float64)
    z = d[vv, uu]
    keep = z >= np.percentile(z, 40)  # the surface is behind what stands on it: start from the far pixels
    for _ in range(3):  # then refit on the pixels the plane explains (another object in the ring drops out)
        coef, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
        resid = np.abs(A @ coef - z)
        keep = resid <= max(2.0 * np.median(resid[keep]), 1e-3)
    fv, fu = np.nonzero(fg)
    dd = d[fv, fu]
    surface = np.stack([fu, fv, np.ones_like(fu)], 1).astype(np.float64) @ coef
    on = (dd > 0) & np.isfinite(dd) & (np.abs(dd - surface) <= tol)
    if (~on).sum() < len(fv) / 3:
        return fg
    out = fg.copy()
    out[fv[on], fu[on]] = False
    return out


def grabcut_mask(rgb: np.ndarray, depth: np.ndarray | None, prompt: MaskPrompt,
                 config: GrabCutConfig = GrabCutConfig()) -> np.ndarray:
    """(H, W) bool mask of one prompt (see the module docstring)."""
    rgb = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"grabcut: rgb should be (H, W, 3) uint8, got {rgb.shape}.")
    h, w = rgb.shape[:2]
    validate_prompt(prompt, h, w)
    if depth is not None and np.shape(depth) != (h, w):
        raise ValueError(f"grabcut: depth should be ({h}, {w}) to match the image, got {np.shape(depth)}.")
    rect = _rect(prompt, h, w)
    mask = np.full((h, w), cv2.GC_BGD, np.uint8)
    u0, v0, rw, rh = rect
    mask[v0:v0 + rh, u0:u0 + rw] = cv2.GC_PR_FGD
    labels = prompt.labels or (1,) * len(prompt.points)
    seeds = []
    for (u, v), lab in zip(prompt.points, labels):
        cv2.circle(mask, (int(round(u)), int(round(v))), SEED_RADIUS_PX, cv2.GC_FGD if lab else cv2.GC_BGD, -1)
        if lab:
            seeds.append((int(np.clip(round(u), 0, w - 1)), int(np.clip(round(v), 0, h - 1))))
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    cv2.grabCut(bgr, mask, None, bgd, fgd, int(config.iterations), cv2.GC_INIT_WITH_MASK)
    fg = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    if depth is not None and config.depth_tol > 0 and fg.any():
        fg = _off_the_surface(fg, np.asarray(depth, dtype=np.float64), rect, config.depth_tol)
    return _component(fg, seeds) if fg.any() else fg


class GrabCutSegmenter:
    """The segmenter that needs no model: GrabCut per prompt, the same interface as `SamSegmenter`."""

    name = NAME

    def __init__(self, config: GrabCutConfig = GrabCutConfig()) -> None:
        self.config = config

    def segment(self, rgb: np.ndarray, prompts: Sequence[MaskPrompt], ctx: StageContext | None = None,
                depth: np.ndarray | None = None) -> Segmentation:
        """Every prompt's mask and the instance image; `depth` (metres, 0 unknown) sharpens the masks."""
        ctx = ctx or StageContext()
        if not prompts:
            raise ValueError("grabcut: give at least one MaskPrompt (a box or points per object).")
        masks, scores = [], []
        for k, p in enumerate(prompts):
            ctx.check()
            m = grabcut_mask(rgb, depth, p, self.config)
            u0, v0, rw, rh = _rect(p, *np.shape(rgb)[:2])
            masks.append(m)
            scores.append(float(m.sum()) / float(rw * rh))
            ctx.progress((k + 1) / len(prompts), f"grabcut: {p.name} ({int(m.sum())} px)")
        stack = np.stack(masks)
        ids, names = instance_image(stack, scores, [p.name for p in prompts])
        return Segmentation(masks=stack, scores=np.asarray(scores), names=tuple(p.name for p in prompts),
                            instance_masks=ids, instance_names=names, backend=NAME)
