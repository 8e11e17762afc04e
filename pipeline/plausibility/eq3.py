"""Visual plausibility s_vis (paper Eq. 3): cosine discrepancy between predicted and observed latents.

For a rollout V = {v_t}, anchors s slide over the frames; at each anchor an encoder E processes the
C context frames v_{s-C+1..s}, a predictor P forecasts the latents of the next M frames, and

    s_vis(V) = mean_s ( 1 - cos(z_pred_s, z_obs_s) ).

This module holds what every backend shares: the Protocol, the anchor rule and the cosine
discrepancy. The paper's encoder and predictor are V-JEPA-2's (`vjepa2.py`); `embedded.py` is the CPU
stand-in.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from pipeline.core.context import StageContext
from pipeline.core.types import Plausibility, RolloutSet


class PlausibilityBackend(Protocol):
    """Scores every rollout of a set with Eq. 3; lower is more plausible."""

    name: str

    def score(self, rollouts: RolloutSet, ctx: StageContext) -> Plausibility:
        """Return s_vis (N,) and the per-anchor discrepancies (N, S)."""
        ...


def anchor_indices(num_frames: int, context: int, predict: int, stride: int, who: str = "plausibility") -> np.ndarray:
    """(S,) anchors s of Eq. 3 (the last of C context frames, 0-based) of a T-frame rollout, every backend's rule.

    Anchor s predicts frames s+1 .. s+M from frames s-C+1 .. s; anchors start at C-1, step by `stride`.
    """
    if num_frames < context + predict:
        raise ValueError(
            f"{who}: rollouts need at least C + M = {context + predict} frames, got T = {num_frames}; "
            "lower the context / predict frames of its config."
        )
    return np.arange(context - 1, num_frames - predict, stride, dtype=np.int64)


def common_length(rollouts: RolloutSet, who: str) -> int:
    """T of a non-empty set of rollouts that all have T frames (what Eq. 3 scores side by side)."""
    if rollouts.count == 0:
        raise ValueError(f"{who}: rollouts is empty; expected at least one rollout.")
    T = int(rollouts.rollouts[0].frames.shape[0])
    for r in rollouts.rollouts:
        if r.frames.shape[0] != T:
            raise ValueError(
                f"{who}: rollout {r.index} has {r.frames.shape[0]} frames, expected "
                f"T = {T} like rollout {rollouts.rollouts[0].index} (all rollouts need the same length)."
            )
    return T


def cosine_discrepancy(z_pred: np.ndarray | torch.Tensor, z_obs: np.ndarray | torch.Tensor) -> np.ndarray:
    """1 - cos(z_pred, z_obs) over the last axis (the summand of Eq. 3).

    Two all-zero latents are identical (discrepancy 0); one all-zero latent against a non-zero one
    gives 1.

    Args:
        z_pred: (..., D) predicted latents.
        z_obs: (..., D) observed latents, same shape.

    Returns:
        (...) float64 discrepancies in [0, 2].
    """
    a = torch.as_tensor(z_pred, dtype=torch.float64)
    b = torch.as_tensor(z_obs, dtype=torch.float64)
    if a.shape != b.shape:
        raise ValueError(f"cosine_discrepancy: z_pred {tuple(a.shape)} and z_obs {tuple(b.shape)} should have the same shape.")
    na = torch.linalg.vector_norm(a, dim=-1)
    nb = torch.linalg.vector_norm(b, dim=-1)
    dot = (a * b).sum(-1)
    both_zero = (na == 0) & (nb == 0)
    cos = torch.where(both_zero, torch.ones_like(dot), dot / torch.clamp(na * nb, min=1e-300))
    return (1.0 - torch.clamp(cos, -1.0, 1.0)).numpy()


def s_vis_from_latents(z_pred: np.ndarray, z_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 3 from latents: (s_vis (N,), per_anchor (N, S)) for (N, S, D) predicted/observed latents."""
    if np.ndim(z_pred) != 3:
        raise ValueError(f"s_vis_from_latents: z_pred should have shape (N, S, D), got {np.shape(z_pred)}.")
    per_anchor = cosine_discrepancy(z_pred, z_obs)
    return per_anchor.mean(axis=1), per_anchor


def patch_discrepancy(z_pred: np.ndarray | torch.Tensor, z_obs: np.ndarray | torch.Tensor,
                      top_k: int | None = None) -> np.ndarray:
    """Eq. 3 summand over patches: 1 - cos per patch, then the mean over all patches or over the `top_k` largest.

    Args:
        z_pred: (..., P, D) predicted latents of P patches (or tokens).
        z_obs: (..., P, D) observed latents, same shape.
        top_k: None averages every patch (V-JEPA-2's mean over target tokens); k averages the k most
            surprising patches (a defect that is small in the frame is not diluted by the static background).

    Returns:
        (...) float64 discrepancies in [0, 2].
    """
    d = cosine_discrepancy(z_pred, z_obs)
    if top_k is None or top_k >= d.shape[-1]:
        return d.mean(axis=-1)
    if top_k < 1:
        raise ValueError(f"patch_discrepancy: top_k should be >= 1 or None, got {top_k}.")
    return np.partition(d, d.shape[-1] - top_k, axis=-1)[..., -top_k:].mean(axis=-1)
