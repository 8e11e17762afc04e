"""The embedded plausibility backend: Eq. 3 with a fixed feature map and a linear predictor.

The paper uses V-JEPA-2's encoder and predictor. This CPU stand-in keeps the formula, the sliding
window and the anchor rule of `eq3.py` but replaces both networks: a FIXED, seeded random
convolutional feature map and a LINEAR least-squares extrapolation in time. It is not V-JEPA-2, and
its `name` says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.context import StageContext
from pipeline.core.types import Plausibility, RolloutSet
from pipeline.plausibility.eq3 import anchor_indices, common_length, cosine_discrepancy


def linear_extrapolation_weights(context: int, predict: int) -> np.ndarray:
    """(M, C) weights W so that W @ f_{1..C} is the least-squares line through C samples at t = C+1..C+M.

    The weights of each row sum to 1, so predicting latents relative to a reference frame is the
    same as predicting the latents and then subtracting the reference.
    """
    t = np.arange(context, dtype=np.float64)
    A = np.stack([np.ones_like(t), t], axis=1)  # (C, 2)
    tf = np.arange(context, context + predict, dtype=np.float64)
    Af = np.stack([np.ones_like(tf), tf], axis=1)  # (M, 2)
    return Af @ np.linalg.pinv(A)


@dataclass(frozen=True)
class EmbeddedPlausibilityConfig:
    """The embedded Eq. 3 stand-in: window sizes and the fixed feature map."""

    context: int = 8  # C context frames per anchor
    predict: int = 4  # M predicted frames per anchor
    stride: int = 2  # frames between anchors
    seed: int = 0  # seeds the random convolution filters
    work_size: tuple[int, int] = (80, 60)  # (W, H) every frame is resized to before encoding
    blur_sigma: float = 3.0  # Gaussian blur of the work image, pixels (features must vary smoothly with motion)
    channels: int = 16  # random filters; features are their signed and rectified responses
    kernel: int = 5  # filter side, pixels of the work image
    grids: tuple[tuple[int, int], ...] = ((6, 8), (12, 16))  # (rows, cols) of the pooling grids
    static_floor: float = 2e-3  # per-element feature change below which a window counts as static


class EmbeddedPlausibility:
    """Embedded stand-in for V-JEPA-2 in Eq. 3: fixed random conv features + linear predictor.

    Encoder: each frame is resized to `work_size` and blurred (`blur_sigma`: a linear predictor can
    only follow features that change smoothly as things move), filtered by `channels` seeded zero-mean random
    colour filters (so uniform brightness does not register, edges and texture do), the signed and
    rectified responses are average-pooled on the `grids`. The latent of a window is the change of
    these features relative to the first context frame (so the static background cancels), plus one
    constant component `static_floor * sqrt(dim)` so that windows where nothing changes compare as
    equal instead of as noise. Predictor: per feature, the least-squares line through the C context
    latents, extrapolated over the next M frames. Not V-JEPA-2: no learned weights at all.

    What it catches: teleports, disappearances, flicker and non-rigid shape changes that do not
    follow a straight line in feature space. What it cannot: anything smooth, including a steady
    monotonic stretch of an object (a linear trend is predictable); it also scores smooth
    acceleration above constant velocity. V-JEPA-2 brings the learned prior that this lacks.
    """

    name = "embedded:fixed-features+linear-predictor"

    def __init__(self, config: EmbeddedPlausibilityConfig = EmbeddedPlausibilityConfig()):
        if config.context < 2:
            raise ValueError(f"EmbeddedPlausibilityConfig.context: C should be >= 2 for a line fit, got {config.context}.")
        if config.predict < 1:
            raise ValueError(f"EmbeddedPlausibilityConfig.predict: M should be >= 1, got {config.predict}.")
        if config.stride < 1:
            raise ValueError(f"EmbeddedPlausibilityConfig.stride: should be >= 1, got {config.stride}.")
        self.config = config
        g = torch.Generator().manual_seed(int(config.seed))
        k = config.kernel
        w = torch.randn(config.channels, 3, k, k, generator=g, dtype=torch.float32)
        w = w - w.mean(dim=(1, 2, 3), keepdim=True)
        self._filters = w / torch.linalg.vector_norm(w.flatten(1), dim=1)[:, None, None, None]
        self._weights = torch.as_tensor(linear_extrapolation_weights(config.context, config.predict), dtype=torch.float32)

    def anchors(self, num_frames: int) -> np.ndarray:
        """(S,) anchor frame indices s (the last context frame, 0-based) for a rollout of T frames."""
        return anchor_indices(num_frames, self.config.context, self.config.predict, self.config.stride,
                              who="EmbeddedPlausibility")

    def encode(self, frames: np.ndarray) -> torch.Tensor:
        """Per-frame features (T, D) float32 of (T, H, W, 3) uint8 frames."""
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"EmbeddedPlausibility.encode: frames should be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}.")
        Wk, Hk = self.config.work_size
        sig = self.config.blur_sigma
        small = np.stack(
            [
                cv2.GaussianBlur(cv2.resize(f, (Wk, Hk), interpolation=cv2.INTER_AREA).astype(np.float32), (0, 0), sig)
                if sig > 0
                else cv2.resize(f, (Wk, Hk), interpolation=cv2.INTER_AREA).astype(np.float32)
                for f in frames
            ]
        )
        x = torch.from_numpy(small).permute(0, 3, 1, 2).div_(255.0)
        r = F.conv2d(x, self._filters, padding=self.config.kernel // 2)
        r = torch.cat([r, r.abs()], dim=1)
        feats = [F.adaptive_avg_pool2d(r, g).flatten(1) for g in self.config.grids]
        return torch.cat(feats, dim=1)

    def score(self, rollouts: RolloutSet, ctx: StageContext | None = None) -> Plausibility:
        """s_vis of every rollout (lower is more plausible)."""
        ctx = ctx or StageContext()
        T = common_length(rollouts, "EmbeddedPlausibility.score")
        anchors = self.anchors(T)
        feats = []
        for n, r in enumerate(rollouts.rollouts):
            ctx.check()
            feats.append(self.encode(r.frames))
            ctx.progress(0.8 * (n + 1) / rollouts.count, f"plausibility: encoded rollout {n + 1}/{rollouts.count}")
        Fz = torch.stack(feats)  # (N, T, D)
        C, M = self.config.context, self.config.predict
        N, D = Fz.shape[0], Fz.shape[2]
        tau = self.config.static_floor * float(np.sqrt(M * D))
        per_anchor = np.zeros((N, len(anchors)))
        for j, s in enumerate(anchors):
            ctx.check()
            z_pred, z_obs = self._window_latents(Fz[:, s - C + 1 : s + 1], Fz[:, s + 1 : s + M + 1], tau)
            per_anchor[:, j] = cosine_discrepancy(z_pred, z_obs)
        ctx.progress(1.0, "plausibility: done")
        return Plausibility(
            s_vis=per_anchor.mean(axis=1),
            per_anchor=per_anchor,
            anchors=anchors,
            context=C,
            predict=M,
            backend=self.name,
        )

    def _window_latents(self, ctx_feats: torch.Tensor, fut_feats: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Predicted and observed latents (N, M*D + 1) of one anchor from (N, C, D) and (N, M, D)."""
        ref = ctx_feats[:, :1]
        pred = torch.einsum("mc,ncd->nmd", self._weights, ctx_feats) - ref
        obs = fut_feats - ref
        const = torch.full((pred.shape[0], 1), tau, dtype=pred.dtype)
        return torch.cat([pred.flatten(1), const], 1), torch.cat([obs.flatten(1), const], 1)
