"""The embedded plausibility backend: Eq. 3 with a learned latent world model (`world_model.py`).

For every anchor s (`eq3.anchor_indices`, the V-JEPA-2 backend's rule) the encoder E sees only the
C context frames v_{s-C+1..s}; the predictor P forecasts the per-patch latents of the next M frames;
the observed latents of those frames come from the target encoder (E's EMA). The anchor's discrepancy
is `eq3.patch_discrepancy`: per patch and predicted frame 1 - cos of the D-dim latents, the
mean over the `top_k` most surprising patches, then the mean over the M frames; s_vis is the mean over
anchors (Eq. 3). Trained self-supervised on clean rollouts only (`training.py`, `docs/world-model.md`).

The weights ship in `pipeline/plausibility/weights/`; a missing, corrupt or mismatched file is an
error that names it and the expected hash, never a silent fallback.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from pipeline.core.context import StageContext
from pipeline.core.types import Plausibility, RolloutSet
from pipeline.plausibility.eq3 import anchor_indices, common_length, cosine_discrepancy, patch_discrepancy
from pipeline.plausibility.world_model import WorldModelSpec, build_modules, read_weights, sha256_file

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED_WEIGHTS = WEIGHTS_DIR / "latent_world_model.bin"
SHIPPED_SHA256 = "74e1082de19d986bc05150cbf5e98824317a934d44688ea85ac4119ef358164f"  # sha256 of SHIPPED_WEIGHTS, recorded when they were trained (docs/world-model.md)
RETRAIN = "emboalign-viz world-model train"


class WeightsError(ValueError):
    """The latent world model's weights file is missing, corrupt or not the expected one."""


@dataclass(frozen=True)
class LatentWorldConfig:
    """Where the weights are, which hash they must have, and how Eq. 3 aggregates."""

    weights: str | None = None  # None: the shipped file
    sha256: str | None = SHIPPED_SHA256  # expected sha256 of the file; None accepts any (its hash is still in `name`)
    context: int | None = None  # C expected by the caller (PipelineConfig); None: the weights' own
    predict: int | None = None  # M expected by the caller; None: the weights' own
    stride: int = 2  # frames between anchors (the V-JEPA-2 backend's default)
    top_k: int = 8  # patches averaged per predicted frame (of 40 x 30)
    batch: int = 32  # anchors per predictor pass
    threads: int | None = 1  # torch threads while scoring (restored after; the same scores on any machine); None: torch's


class LatentWorldModel:
    """Embedded s_vis backend: a small learned encoder, its EMA target and a latent predictor (torch, CPU).

    Not V-JEPA-2: a few hundred kB of weights trained on the embedded tabletop's clean rollouts; its
    `name` ("embedded:latent-world-model@<sha256[:12]>") says so and records the weights' hash.
    """

    def __init__(self, config: LatentWorldConfig = LatentWorldConfig()):
        self.config = config
        path = Path(config.weights) if config.weights else SHIPPED_WEIGHTS
        expected = config.sha256 or "(any)"
        hint = f"run `{RETRAIN}`" + ("" if config.weights else f" (it rebuilds {path})")
        if not path.is_file():
            raise WeightsError(f"latent world model: weights file {path} is missing (expected sha256 {expected}); {hint}.")
        sha = sha256_file(path)
        if config.sha256 is not None and sha != config.sha256:
            raise WeightsError(f"latent world model: weights file {path} has sha256 {sha}, expected {config.sha256}; "
                               f"the file is corrupt or from another training: {hint}.")
        try:
            spec, tensors, meta = read_weights(path)
            self.encoder, self.target, self.predictor = build_modules(spec, tensors)
        except ValueError as exc:
            raise WeightsError(f"latent world model: weights file {path} does not load ({exc}); expected sha256 "
                               f"{expected}; {hint}.") from exc
        for want, have, what in ((config.context, spec.context, "context C"), (config.predict, spec.predict, "predict M")):
            if want is not None and want != have:
                raise WeightsError(f"latent world model: weights file {path} was trained with {what} = {have}, the "
                                   f"pipeline asks for {want}; {hint} with matching sizes, or set them to {have}.")
        if config.stride < 1:
            raise ValueError(f"LatentWorldConfig.stride: should be >= 1, got {config.stride}.")
        self.spec: WorldModelSpec = spec
        self.meta = meta
        self.sha256 = sha
        self.path = path
        self.name = f"embedded:latent-world-model@{sha[:12]}"

    def anchors(self, num_frames: int) -> np.ndarray:
        """(S,) anchor frame indices s (the last context frame, 0-based) for a rollout of T frames."""
        return anchor_indices(num_frames, self.spec.context, self.spec.predict, self.config.stride, who="LatentWorldModel")

    def preprocess(self, frames: np.ndarray) -> torch.Tensor:
        """(T, 3, H, W) float32 in [0, 1] at the work size from (T, H, W, 3) uint8 frames."""
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"LatentWorldModel: frames should be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}.")
        W, H = self.spec.work_size
        small = np.stack([f if f.shape[:2] == (H, W) else cv2.resize(f, (W, H), interpolation=cv2.INTER_AREA)
                          for f in frames])
        return torch.from_numpy(small).permute(0, 3, 1, 2).float().div_(255.0)

    @torch.no_grad()
    def window_latents(self, frames: np.ndarray, anchors: np.ndarray):
        """Yield (z_pred, z_obs), each (b, M, P, D), for successive batches of the anchors of one rollout.

        The encoder sees each anchor's C context frames only; the target encoder gives the next M frames'.
        """
        C, M = self.spec.context, self.spec.predict
        x = self.preprocess(frames)
        z_ctx = self.encoder(x[: int(anchors[-1]) + 1])  # frames that are some anchor's context
        z_obs = self.target(x[C:])  # frames that are some anchor's future
        for j in range(0, len(anchors), self.config.batch):
            a = anchors[j : j + self.config.batch]
            zc = torch.stack([z_ctx[s - C + 1 : s + 1] for s in a])  # (b, C, D, h, w)
            zo = torch.stack([z_obs[s + 1 - C : s + M + 1 - C] for s in a])  # (b, M, D, h, w)
            zp = self.predictor(zc)
            yield zp.flatten(3).transpose(2, 3), zo.flatten(3).transpose(2, 3)

    def patch_surprise(self, frames: np.ndarray, anchors: np.ndarray) -> np.ndarray:
        """(S, M, P) per-patch 1 - cos of one rollout at each anchor (P = patches of the latent grid)."""
        return np.concatenate([cosine_discrepancy(zp, zo) for zp, zo in self.window_latents(frames, anchors)])

    @torch.no_grad()
    def score(self, rollouts: RolloutSet, ctx: StageContext | None = None) -> Plausibility:
        """s_vis of every rollout (lower is more plausible), with the per-anchor discrepancies."""
        ctx = ctx or StageContext()
        T = common_length(rollouts, "LatentWorldModel.score")
        anchors = self.anchors(T)
        per_anchor = np.zeros((rollouts.count, len(anchors)))
        threads = torch.get_num_threads()
        if self.config.threads is not None:
            torch.set_num_threads(self.config.threads)
        try:
            for n, r in enumerate(rollouts.rollouts):
                ctx.check()
                per_anchor[n] = self.anchor_discrepancy(r.frames, anchors)
                ctx.progress((n + 1) / rollouts.count, f"plausibility: rollout {n + 1}/{rollouts.count} (latent world model)")
        finally:
            torch.set_num_threads(threads)
        return Plausibility(s_vis=per_anchor.mean(axis=1), per_anchor=per_anchor, anchors=anchors,
                            context=self.spec.context, predict=self.spec.predict, backend=self.name)

    def anchor_discrepancy(self, frames: np.ndarray, anchors: np.ndarray) -> np.ndarray:
        """(S,) Eq. 3 summand of one rollout at each anchor (`eq3.patch_discrepancy`, then the mean over the M frames)."""
        return np.concatenate([patch_discrepancy(zp, zo, self.config.top_k).mean(axis=1)
                               for zp, zo in self.window_latents(frames, anchors)])
