"""Wan2.2 image-to-video through diffusers, a real video generator for the rollouts stage.

It returns rollouts exactly as the pipeline consumes them: resized to the observation (K
unchanged: the model was given the observation resized the same way, so resizing back undoes it),
resampled to T frames evenly over the generated clip, encoded as mp4 and decoded again (a
session stores the mp4, and the frames are the decoded ones).

Wan's rules: num_frames = 4k + 1 (the VAE compresses time by 4 after the first frame); height and
width multiples of vae_scale_factor_spatial * patch size (16 for Wan2.1 and Wan2.2-I2V-A14B, whose
VAE compresses 8x; 32 for Wan2.2-TI2V-5B, whose VAE compresses 16x). diffusers rounds *down*
with a warning; `wan_frame_rules` rounds *up* so nothing requested is lost. Licence: Wan is
Apache-2.0.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import cv2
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
from pipeline.core.types import Observation, RolloutSet
from pipeline.rollouts.frames import fit_to_observation, make_rollout, resampled_fps, to_uint8


def wan_frame_rules(t: int, h: int, w: int, *, spatial_multiple: int = 16, temporal_factor: int = 4) -> tuple[int, int, int]:
    """Round a request up to what Wan accepts: (num_frames = k*temporal_factor + 1, height, width).

    Args:
        t: frames wanted (>= 1).
        h, w: size wanted, pixels.
        spatial_multiple: vae_scale_factor_spatial * patch size (16, or 32 for Wan2.2-TI2V-5B).
        temporal_factor: the VAE's temporal compression (4 for every Wan VAE).
    """
    if t < 1 or h < 1 or w < 1:
        raise ValueError(f"wan_frame_rules: t, h, w should be >= 1, got {t}, {h}, {w}.")
    k = math.ceil((t - 1) / temporal_factor)
    m = spatial_multiple
    return k * temporal_factor + 1, math.ceil(h / m) * m, math.ceil(w / m) * m


@dataclass(frozen=True)
class WanI2VConfig:
    """Wan image-to-video through diffusers' WanImageToVideoPipeline.

    `model_id` is a diffusers-format folder or hub id found in the local cache. Wan2.2-TI2V-5B
    (the default) runs on one 80 GB GPU in bf16; "Wan-AI/Wan2.2-I2V-A14B-Diffusers" (two 14B
    experts) needs `cpu_offload` or more memory. Set `native_fps` to the model's: 24 for TI2V-5B,
    16 for Wan2.1 and I2V-A14B.
    """

    model_id: str = "Wan-AI/Wan2.2-TI2V-5B-Diffusers"
    local_files_only: bool = True
    device: str = "auto"
    dtype: str = "bfloat16"  # transformer and text encoder
    vae_dtype: str = "float32"  # Wan's VAE is numerically fragile in half precision
    num_frames: int | None = None  # None: T rounded up to 4k + 1
    height: int | None = None  # None: the observation scaled to `max_area`, aspect kept
    width: int | None = None
    max_area: int = 480 * 832  # pixels of the generated video when height/width are None
    guidance_scale: float = 5.0
    steps: int = 50
    negative_prompt: str = "blurry, distorted, deformed objects, objects appearing or disappearing, camera motion, static"
    max_sequence_length: int = 512
    native_fps: float = 24.0
    cpu_offload: bool = False  # diffusers' enable_model_cpu_offload (needs accelerate)


def generation_size(obs_h: int, obs_w: int, config: WanI2VConfig, spatial_multiple: int) -> tuple[int, int]:
    """(height, width) to generate at: the configured size, else the observation scaled to max_area."""
    if (config.height is None) != (config.width is None):
        raise ValueError("WanI2VConfig: give both height and width, or neither.")
    if config.height is not None and config.width is not None:
        h, w = config.height, config.width
    else:
        s = math.sqrt(config.max_area / (obs_h * obs_w))
        h, w = max(1, round(obs_h * s)), max(1, round(obs_w * s))
    _, h, w = wan_frame_rules(1, h, w, spatial_multiple=spatial_multiple)
    return h, w


class WanI2VGenerator:
    """`VideoGenerator` through diffusers' WanImageToVideoPipeline; rollout i uses seed + i."""

    def __init__(self, config: WanI2VConfig = WanI2VConfig(), pipeline: Any | None = None) -> None:
        """
        Args:
            config: model, device, sizes, sampling.
            pipeline: an already built WanImageToVideoPipeline (else loaded on first use).
        """
        if config.steps < 1:
            raise ValueError(f"WanI2VConfig.steps should be >= 1, got {config.steps}.")
        self.config = config
        self._pipe = pipeline
        self.name = f"wan-i2v:{config.model_id}"

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "WanI2VGenerator":
        """`--video wan[:MODEL_DIR]`: the model folder or hub id (the default model without one)."""
        return cls(WanI2VConfig(device=device, **({"model_id": arg} if arg else {})))

    def load(self) -> Any:
        """Load (once) and return the pipeline on the configured device."""
        if self._pipe is None:
            diffusers = require("diffusers", "Wan image-to-video")
            require("ftfy", "Wan's prompt cleaning")
            cfg = self.config
            kw = dict(local_files_only=cfg.local_files_only)
            # A folder that exists but fails to load is a real error, not missing weights.
            missing = (OSError,) if os.path.isdir(cfg.model_id) else (OSError, ValueError)
            try:
                vae = diffusers.AutoencoderKLWan.from_pretrained(
                    cfg.model_id, subfolder="vae", dtype=resolve_dtype(cfg.vae_dtype), **kw
                )
                require("accelerate", "loading Wan's transformer (diffusers keeps some of its modules in fp32)")
                pipe = diffusers.WanImageToVideoPipeline.from_pretrained(
                    cfg.model_id, vae=vae, dtype=resolve_dtype(cfg.dtype), **kw
                )
            except missing as e:
                raise WeightsMissing(
                    weights_missing_message(
                        "Wan image-to-video", cfg.model_id, cfg.local_files_only,
                        f"hf download {cfg.model_id} --local-dir models/{cfg.model_id.split('/')[-1]}", e,
                    )
                ) from e
            device = resolve_device(cfg.device)
            if cfg.cpu_offload and device.startswith("cuda"):
                pipe.enable_model_cpu_offload()
            else:
                pipe.to(device)
            pipe.set_progress_bar_config(disable=True)
            self._pipe = pipe
        return self._pipe

    def spatial_multiple(self) -> int:
        """vae_scale_factor_spatial * patch size of the loaded pipeline (16, or 32 for TI2V-5B)."""
        pipe = self.load()
        transformer = pipe.transformer if pipe.transformer is not None else pipe.transformer_2
        return int(pipe.vae_scale_factor_spatial) * int(transformer.config.patch_size[1])

    def generate(self, observation: Observation, n: int, t: int, seed: int, ctx: StageContext | None = None) -> RolloutSet:
        """N rollouts of t frames from the observation's image and instruction."""
        torch = require("torch", "Wan image-to-video")
        PIL = require("PIL.Image", "Wan image-to-video")
        ctx = ctx or StageContext()
        if n < 1 or t < 1:
            raise ValueError(f"generate: n and t should be >= 1, got n={n}, t={t}.")
        cfg = self.config
        pipe = self.load()
        H, W = observation.rgb.shape[:2]
        h, w = generation_size(H, W, cfg, self.spatial_multiple())
        temporal = int(pipe.vae_scale_factor_temporal)
        num_frames = wan_frame_rules(cfg.num_frames or t, 1, 1, temporal_factor=temporal)[0]
        image = PIL.fromarray(cv2.resize(observation.rgb, (w, h), interpolation=cv2.INTER_AREA if h * w < H * W else cv2.INTER_CUBIC))
        rollouts = []
        for i in range(n):
            ctx.check()
            sub = ctx.sub(i / n, (i + 1) / n)

            def on_step(_pipe: Any, step: int, _timestep: Any, kwargs: dict, sub: StageContext = sub, i: int = i) -> dict:
                sub.check()
                sub.progress((step + 1) / cfg.steps, f"rollout {i + 1}/{n}: step {step + 1}/{cfg.steps}")
                return kwargs

            out = pipe(
                image=image,
                prompt=observation.instruction,
                negative_prompt=cfg.negative_prompt,
                height=h,
                width=w,
                num_frames=num_frames,
                num_inference_steps=cfg.steps,
                guidance_scale=cfg.guidance_scale,
                generator=torch.Generator(device="cpu").manual_seed(int(seed) + i),
                output_type="np",
                max_sequence_length=cfg.max_sequence_length,
                callback_on_step_end=on_step,
            )
            video = to_uint8(np.asarray(out.frames[0]))
            frames = fit_to_observation(video, t, H, W)
            rollouts.append(make_rollout(i, frames, resampled_fps(cfg.native_fps, len(video), t), self.name))
        ctx.progress(1.0, f"{n} rollouts generated at {w}x{h}, {num_frames} frames each")
        return RolloutSet(rollouts=tuple(rollouts), backend=self.name, seed=int(seed))
