"""Depth Anything V2 per frame (transformers), a real video depth backend.

Its relative checkpoints predict inverse depth up to an unknown affine map that differs from frame to
frame, so the frames are tied together and calibrated on the observation (`pipeline.depth.calibration`)
before lifting; metric checkpoints skip that.

Licences: Depth-Anything-V2-Small is Apache-2.0; Base and Large are CC BY-NC 4.0.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.model_io import (
    WeightsMissing,
    require,
    resolve_device,
    resolve_dtype,
    weights_missing_message,
)
from pipeline.core.types import Rollout
from pipeline.depth.calibration import DepthEstimate, inverse_video_to_depth

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class DepthAnythingConfig:
    """Depth Anything V2 per frame. A checkpoint is a hub id (found in the local cache) or a folder."""

    checkpoint: str = "depth-anything/Depth-Anything-V2-Small-hf"  # Apache-2.0; Base/Large are CC BY-NC
    metric: bool = False  # True for the Metric-{Indoor,Outdoor}-* checkpoints: output is metres already
    local_files_only: bool = True  # this tool never downloads unless told to
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:1" ...
    dtype: str = "float32"  # "float32" | "float16" | "bfloat16"
    batch_size: int = 8  # frames per forward pass
    input_size: int = 518  # short side of the network input (rounded up to a multiple of 14)
    max_depth_m: float = 50.0  # calibrated depth beyond this is marked invalid (0)
    trim: float = 0.4  # fraction ignored by the trimmed least-squares steps of the tie and calibration


def da_input_size(height: int, width: int, input_size: int = 518, multiple: int = 14) -> tuple[int, int]:
    """The network input size for a frame: short side >= input_size, aspect kept, multiples of 14.

    Follows the Depth Anything V2 reference transform (`keep_aspect_ratio`, `lower_bound`,
    `ensure_multiple_of=14`): scale so the short side is `input_size`, round each side to the
    nearest multiple, and round up instead where that would fall below the target.
    """
    s = input_size / min(height, width)

    def fit(x: float) -> int:
        y = int(round(x / multiple) * multiple)
        return y if y >= input_size else int(math.ceil(x / multiple) * multiple)

    return fit(height * s), fit(width * s)


class DepthAnythingV2Depth:
    """`VideoDepth` with Depth Anything V2 run on every frame (transformers, preprocessing in torch).

    Relative checkpoints: the frames are tied in inverse-depth space and, given the observation's
    depth, calibrated to metres (see the module docstring). Metric checkpoints: the model's metres.
    """

    def __init__(self, config: DepthAnythingConfig = DepthAnythingConfig(), model: Any | None = None) -> None:
        """
        Args:
            config: checkpoint, device, dtype, batching.
            model: an already built `DepthAnythingForDepthEstimation` (else loaded on first use).
        """
        if config.batch_size < 1:
            raise ValueError(f"DepthAnythingConfig.batch_size should be >= 1, got {config.batch_size}.")
        if config.input_size < 14:
            raise ValueError(f"DepthAnythingConfig.input_size should be >= 14, got {config.input_size}.")
        self.config = config
        self._model = model
        self.name = f"depth-anything-v2:{config.checkpoint}" + (":metric" if config.metric else "")

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "DepthAnythingV2Depth":
        """`--depth depth-anything[:CHECKPOINT]`: the checkpoint (the default one without)."""
        return cls(DepthAnythingConfig(device=device, **({"checkpoint": arg} if arg else {})))

    def load(self) -> Any:
        """Load (once) and return the model, on the configured device and dtype, in eval mode."""
        if self._model is None:
            transformers = require("transformers", "Depth Anything V2")
            cfg = self.config
            # A folder that exists but fails to load is a real error, not missing weights.
            missing = (OSError,) if os.path.isdir(cfg.checkpoint) else (OSError, ValueError)
            try:
                model = transformers.AutoModelForDepthEstimation.from_pretrained(
                    cfg.checkpoint, local_files_only=cfg.local_files_only, dtype=resolve_dtype(cfg.dtype)
                )
            except missing as e:
                raise WeightsMissing(
                    weights_missing_message(
                        "Depth Anything V2", cfg.checkpoint, cfg.local_files_only,
                        f"hf download {cfg.checkpoint} --local-dir models/{cfg.checkpoint.split('/')[-1]}", e,
                    )
                ) from e
            self._model = model
        model = self._model
        kind = getattr(model.config, "depth_estimation_type", "relative")
        if (kind == "metric") != self.config.metric:
            raise ValueError(
                f"Depth Anything V2: checkpoint {self.config.checkpoint!r} is a {kind} model but the config says "
                f"metric={self.config.metric}; set DepthAnythingConfig(metric={kind == 'metric'})."
            )
        return model.to(resolve_device(self.config.device)).eval()

    def predict(self, frames: np.ndarray, ctx: StageContext | None = None) -> np.ndarray:
        """(T, H, W, 3) uint8 RGB -> (T, H, W) float32 raw model output at the frame size.

        Relative checkpoints give relative inverse depth (larger = nearer), metric ones metres.
        """
        torch = require("torch", "Depth Anything V2")
        F = torch.nn.functional
        ctx = ctx or StageContext()
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"frames should be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}.")
        model = self.load()
        param = next(model.parameters())
        T, H, W = frames.shape[:3]
        h, w = da_input_size(H, W, self.config.input_size)
        mean = torch.tensor(IMAGENET_MEAN, device=param.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=param.device).view(1, 3, 1, 1)
        out = np.empty((T, H, W), dtype=np.float32)
        bs = self.config.batch_size
        with torch.inference_mode():
            for s in range(0, T, bs):
                ctx.check()
                x = torch.from_numpy(np.ascontiguousarray(frames[s : s + bs])).to(param.device)
                x = x.permute(0, 3, 1, 2).float() / 255.0
                x = F.interpolate(x, size=(h, w), mode="bicubic", align_corners=False, antialias=(h < H or w < W))
                x = ((x.clamp(0.0, 1.0) - mean) / std).to(param.dtype)
                pred = model(pixel_values=x).predicted_depth  # (B, h, w)
                pred = F.interpolate(pred[:, None].float(), size=(H, W), mode="bilinear", align_corners=False)[:, 0]
                out[s : s + len(pred)] = pred.cpu().numpy()
                ctx.progress(min(s + bs, T) / T, f"depth frame {min(s + bs, T)}/{T}")
        return out

    def estimate(
        self,
        rollout: Rollout,
        ctx: StageContext | None = None,
        reference_depth: np.ndarray | None = None,
        static_mask: np.ndarray | None = None,
    ) -> np.ndarray:
        """(T, H, W) float32 depth of `rollout`; 0 where unknown.

        Args:
            rollout: the video.
            ctx: progress and cancellation.
            reference_depth: (H, W) observation depth in metres; with it a relative checkpoint's
                output is calibrated to metres, without it the result is frame-tied relative depth
                (1 / inverse depth, frame 0's median = 1, a zero inverse-depth shift assumed).
            static_mask: (H, W) or (T, H, W) bool background that does not move (used to tie the
                frames); None = every pixel, the trimming rejects what moves.
        """
        return self.estimate_detailed(rollout, ctx, reference_depth, static_mask).depth

    def estimate_detailed(
        self,
        rollout: Rollout,
        ctx: StageContext | None = None,
        reference_depth: np.ndarray | None = None,
        static_mask: np.ndarray | None = None,
    ) -> "DepthEstimate":
        """Like `estimate`, with the raw output, the frame tie and the calibration for the debugger."""
        ctx = ctx or StageContext()
        raw = self.predict(rollout.frames, ctx.sub(0.0, 0.9))
        if self.config.metric:
            depth = np.where(np.isfinite(raw) & (raw > 0), raw, 0.0).astype(np.float32)
            return DepthEstimate(depth=depth, raw=raw, tie=None, calibration=None, backend=self.name)
        cfg = self.config
        return inverse_video_to_depth(
            raw, reference_depth, static_mask, tie=True, trim=cfg.trim, max_depth_m=cfg.max_depth_m, backend=self.name
        )
