"""The embedded depth backend: the simulator's rendered depth under an unknown affine map and noise.

It does not estimate anything: it reads the rendered depth and degrades it the way a monocular
estimator would (an unknown affine map per rollout, noise, blur at depth edges). Its name says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Rollout


@dataclass(frozen=True)
class EmbeddedDepthConfig:
    """How the embedded backend degrades the simulator's rendered depth."""

    seed: int = 0
    scale_range: tuple[float, float] = (0.5, 2.0)  # a, drawn log-uniformly
    shift_range: tuple[float, float] = (-0.3, 0.3)  # b, metres, drawn uniformly
    noise: float = 0.005  # multiplicative Gaussian noise (std, fraction of D_hat)
    noise_add: float = 0.001  # additive Gaussian noise (std, relative-depth units)
    edge_blur: int = 5  # box-filter size mixing depths across edges (0 = off)
    edge_threshold: float = 0.03  # metres of depth change between neighbours that marks an edge
    min_relative: float = 1e-3  # valid D_hat is kept above this so it stays distinguishable from 0


class EmbeddedDepth:
    """Embedded stand-in for a video depth model: simulator depth under an unknown affine map.

    D_hat = (D - b) / a per rollout, with (a, b) seeded from (config.seed, rollout index), plus noise
    and blur at depth edges. Invalid (0) pixels stay 0. It is not a depth estimator.
    """

    name = "embedded:sim-depth+affine-corruption"

    def __init__(self, rendered: Callable[[int], np.ndarray], config: EmbeddedDepthConfig = EmbeddedDepthConfig()):
        """
        Args:
            rendered: rollout index -> (T, H, W) float32 rendered depth, metres (0 = invalid).
            config: corruption parameters.
        """
        lo, hi = config.scale_range
        if not (0 < lo <= hi):
            raise ValueError(f"EmbeddedDepthConfig.scale_range: expected 0 < lo <= hi, got {config.scale_range}.")
        if config.edge_blur < 0:
            raise ValueError(f"EmbeddedDepthConfig.edge_blur: expected >= 0, got {config.edge_blur}.")
        self._rendered = rendered
        self.config = config

    def injected_affine(self, index: int) -> tuple[float, float]:
        """The (a, b) injected for rollout `index`, so that D = a * D_hat + b. For tests only."""
        rng = np.random.default_rng([self.config.seed, int(index), 0])
        lo, hi = self.config.scale_range
        a = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        b = float(rng.uniform(*self.config.shift_range))
        return a, b

    def estimate(self, rollout: Rollout, ctx: StageContext | None = None) -> np.ndarray:
        """Relative depth (T, H, W) float32 for `rollout`; 0 where unknown."""
        ctx = ctx or StageContext()
        D = np.asarray(self._rendered(rollout.index), dtype=np.float32)
        T = rollout.frames.shape[0]
        H, W = rollout.frames.shape[1:3]
        if D.shape != (T, H, W):
            raise ValueError(
                f"EmbeddedDepth: rendered depth of rollout {rollout.index} should have shape "
                f"({T}, {H}, {W}) like its frames, got {D.shape}."
            )
        cfg = self.config
        a, b = self.injected_affine(rollout.index)
        rng = np.random.default_rng([cfg.seed, int(rollout.index), 1])
        out = np.zeros_like(D)
        for t in range(T):
            ctx.check()
            valid = np.isfinite(D[t]) & (D[t] > 0)
            d = np.where(valid, D[t], 0.0).astype(np.float32)
            if cfg.edge_blur > 1:
                d = _blur_edges(d, valid, cfg.edge_blur, cfg.edge_threshold)
            d_hat = (d - b) / a
            d_hat = d_hat * (1.0 + cfg.noise * rng.standard_normal(d.shape, dtype=np.float32))
            d_hat = d_hat + cfg.noise_add * rng.standard_normal(d.shape, dtype=np.float32)
            out[t] = np.where(valid, np.maximum(d_hat, cfg.min_relative), 0.0)
            ctx.progress((t + 1) / T, f"depth rollout {rollout.index}: frame {t + 1}/{T}")
        return out


def _blur_edges(d: np.ndarray, valid: np.ndarray, ksize: int, threshold: float) -> np.ndarray:
    """Replace depth near edges by a valid-weighted box average (flying pixels, soft boundaries)."""
    pad = np.pad(d, 1, mode="edge")
    jump = np.maximum.reduce(
        [np.abs(pad[1:-1, 2:] - d), np.abs(pad[1:-1, :-2] - d), np.abs(pad[2:, 1:-1] - d), np.abs(pad[:-2, 1:-1] - d)]
    )
    edge = ((jump > threshold) & valid).astype(np.uint8)
    if not edge.any():
        return d
    edge = cv2.dilate(edge, np.ones((ksize, ksize), np.uint8)).astype(bool) & valid
    w = valid.astype(np.float32)
    num = cv2.blur(d * w, (ksize, ksize), borderType=cv2.BORDER_REFLECT)
    den = cv2.blur(w, (ksize, ksize), borderType=cv2.BORDER_REFLECT)
    mixed = np.where(den > 0, num / np.maximum(den, 1e-12), d)
    return np.where(edge, mixed, d).astype(np.float32)
