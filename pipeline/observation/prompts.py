"""Prompts and their masks, with no model: what SAM (`sam.py`) and GrabCut (`grabcut.py`) take and give.

A `MaskPrompt` names one object and marks it by points and / or a box in image pixels; a `Segmentation`
holds every prompt's mask and the (H, W) instance-id image they make (`instance_image`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class MaskPrompt:
    """One object to segment: points and / or a box, in image pixels (u right, v down)."""

    name: str  # object name, becomes the instance name
    points: tuple[tuple[float, float], ...] = ()  # (u, v) pixels
    labels: tuple[int, ...] = ()  # per point: 1 foreground, 0 background; empty = all foreground
    box: tuple[float, float, float, float] | None = None  # (u0, v0, u1, v1) pixels, u0 < u1, v0 < v1


@dataclass(frozen=True)
class Segmentation:
    """Masks of every prompt and the instance-id image they make."""

    masks: np.ndarray  # (K, H, W) bool, mask of prompt k
    scores: np.ndarray  # (K,) float64 predicted IoU of each mask
    names: tuple[str, ...]  # (K,) prompt names
    instance_masks: np.ndarray  # (H, W) int32 instance id per pixel: k + 1 for prompt k, 0 = background
    instance_names: dict[int, str] = field(default_factory=dict)  # instance id -> name
    backend: str = ""  # "sam:<checkpoint>" or "sam2:<checkpoint>"


def validate_prompt(prompt: MaskPrompt, height: int, width: int) -> None:
    """Raise ValueError, naming the prompt, when it cannot be used on a (height, width) image."""
    who = f"MaskPrompt {prompt.name!r}"
    if not prompt.name:
        raise ValueError("MaskPrompt: name should be a non-empty object name.")
    if not prompt.points and prompt.box is None:
        raise ValueError(f"{who}: give at least one point or a box.")
    pts = np.asarray(prompt.points, dtype=np.float64).reshape(-1, 2) if prompt.points else np.zeros((0, 2))
    if len(prompt.points) and np.shape(prompt.points)[-1] != 2:
        raise ValueError(f"{who}: points should be (u, v) pairs, got {prompt.points!r}.")
    bad = ~np.isfinite(pts).all(1) | (pts[:, 0] < 0) | (pts[:, 0] >= width) | (pts[:, 1] < 0) | (pts[:, 1] >= height)
    if bad.any():
        raise ValueError(
            f"{who}: point {tuple(pts[np.argmax(bad)])} is outside the {width}x{height} image "
            f"(u in [0, {width}), v in [0, {height}))."
        )
    if prompt.labels and len(prompt.labels) != len(prompt.points):
        raise ValueError(f"{who}: {len(prompt.labels)} labels for {len(prompt.points)} points.")
    if any(lab not in (0, 1) for lab in prompt.labels):
        raise ValueError(f"{who}: labels should be 1 (foreground) or 0 (background), got {prompt.labels!r}.")
    if prompt.labels and not any(prompt.labels) and prompt.box is None:
        raise ValueError(f"{who}: only background points; give a foreground point or a box.")
    if prompt.box is not None:
        if len(prompt.box) != 4:
            raise ValueError(f"{who}: box should be (u0, v0, u1, v1), got {prompt.box!r}.")
        u0, v0, u1, v1 = (float(c) for c in prompt.box)
        if not np.isfinite([u0, v0, u1, v1]).all() or not (0 <= u0 < u1 <= width and 0 <= v0 < v1 <= height):
            raise ValueError(
                f"{who}: box {prompt.box!r} should satisfy 0 <= u0 < u1 <= {width} and 0 <= v0 < v1 <= {height} "
                "(inside the image, xyxy)."
            )


def instance_image(masks: np.ndarray, scores: Sequence[float], names: Sequence[str]) -> tuple[np.ndarray, dict[int, str]]:
    """(H, W) int32 instance ids (k + 1 for mask k, 0 elsewhere) and id -> name, from (K, H, W) bool masks.

    Where masks overlap, the one with the higher score wins (the earlier one on a tie).
    """
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"instance_image: masks should be (K, H, W), got {masks.shape}.")
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape != (masks.shape[0],) or len(names) != masks.shape[0]:
        raise ValueError(
            f"instance_image: {masks.shape[0]} masks need as many scores and names, got {scores.shape} and {len(names)}."
        )
    ids = np.zeros(masks.shape[1:], dtype=np.int32)
    best = np.full(masks.shape[1:], -np.inf)
    for k in range(masks.shape[0]):
        win = masks[k] & (scores[k] > best)
        ids[win] = k + 1
        best[win] = scores[k]
    return ids, {k + 1: str(n) for k, n in enumerate(names)}
