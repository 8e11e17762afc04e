"""Real video generators for the rollouts stage: Wan2.2 image-to-video through diffusers, and an
external command for models run elsewhere (LVP, a Wan2.1 fine-tune in its original format, a
remote job) that writes N videos into a folder.

Both return rollouts exactly as the pipeline consumes them: resized to the observation (K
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
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.model_io import (
    ExternalCommandError,
    WeightsMissing,
    format_command,
    require,
    resolve_device,
    resolve_dtype,
    run_command,
    weights_missing_message,
)
from pipeline.core.types import Observation, Rollout, RolloutSet
from pipeline.core.video import decode_mp4, encode_mp4

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")


# ----------------------------------------------------------------------------------------------
# Frames: time resampling and resizing to the observation
# ----------------------------------------------------------------------------------------------


def fit_to_observation(frames: np.ndarray, t: int, height: int, width: int) -> np.ndarray:
    """(F, h, w, 3) generated frames -> (t, height, width, 3): the rule every video backend shares
    (`pipeline.rollouts.folder.resample_plan`: evenly spaced frames, centre crop to the observation's
    aspect, then resize)."""
    from pipeline.rollouts.folder import apply_plan, resample_plan

    frames = np.asarray(frames)
    if frames.ndim != 4 or len(frames) < 1:
        raise ValueError(f"frames should have shape (F, H, W, 3) with F >= 1, got {frames.shape}.")
    plan = resample_plan(len(frames), (frames.shape[2], frames.shape[1]), t, (width, height))
    return apply_plan(frames, plan)


def resample_frames(frames: np.ndarray, t: int) -> np.ndarray:
    """(F, H, W, 3) -> (t, H, W, 3): frames at t evenly spaced times over the clip (nearest frame)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or len(frames) < 1:
        raise ValueError(f"frames should have shape (F, H, W, 3) with F >= 1, got {frames.shape}.")
    return fit_to_observation(frames, t, frames.shape[1], frames.shape[2])


def to_uint8(frames: np.ndarray) -> np.ndarray:
    """Float frames in [0, 1] (diffusers' "np" output) or uint8 -> uint8."""
    frames = np.asarray(frames)
    if frames.dtype == np.uint8:
        return frames
    return np.clip(np.rint(frames.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)


def make_rollout(index: int, frames: np.ndarray, fps: float, backend: str) -> Rollout:
    """A rollout whose frames are exactly the decoded frames of its stored mp4."""
    mp4 = encode_mp4(np.ascontiguousarray(frames), fps)
    return Rollout(index=index, frames=decode_mp4(mp4), fps=float(fps), backend=backend, video_mp4=mp4)


def _resampled_fps(native_fps: float, generated: int, t: int) -> float:
    """The frame rate that keeps the clip's duration after resampling `generated` frames to `t`."""
    if generated <= 1 or t <= 1:
        return float(native_fps)
    return float(native_fps) * (t - 1) / (generated - 1)


# ----------------------------------------------------------------------------------------------
# Wan2.2 image-to-video (diffusers)
# ----------------------------------------------------------------------------------------------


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
            rollouts.append(make_rollout(i, frames, _resampled_fps(cfg.native_fps, len(video), t), self.name))
        ctx.progress(1.0, f"{n} rollouts generated at {w}x{h}, {num_frames} frames each")
        return RolloutSet(rollouts=tuple(rollouts), backend=self.name, seed=int(seed))


# ----------------------------------------------------------------------------------------------
# External command (LVP, models run elsewhere)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExternalVideosConfig:
    """A video model run as a command that writes N videos into {out_dir}.

    Template fields: {image} (the observation as PNG), {instruction}, {n}, {t}, {seed}, {out_dir},
    {width}, {height}. Example for LVP (its repo's sampling entry point, run from its checkout):
    `python -m main +name=emboalign algorithm=wan_i2v ... image={image} prompt={instruction}
    n={n} seed={seed} output_dir={out_dir}`. stdout lines `PROGRESS <fraction> <text>` drive the
    progress bar. Videos are read in natural sort order of their paths; the first n are used.
    """

    command: str
    label: str = "external"  # "external-videos:<label>" is the backend name
    timeout_s: float = 3 * 3600.0
    cwd: str | None = None
    fps: float | None = None  # the videos' frame rate; None = read from the files (10 if unknown)


_VIDEO_FIELDS = ("image", "instruction", "n", "t", "seed", "out_dir", "width", "height")


def read_video_file(path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """(F, H, W, 3) uint8 RGB frames and the stored fps (0.0 when unknown) of any video OpenCV reads."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"could not open video {path}")
    frames = []
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    if not frames:
        raise ValueError(f"video {path} holds no decodable frame")
    return np.stack(frames), fps


class ExternalCommandVideos:
    """`VideoGenerator` through an external command; one run makes all N videos."""

    def __init__(self, config: ExternalVideosConfig) -> None:
        if config.timeout_s <= 0:
            raise ValueError(f"ExternalVideosConfig.timeout_s should be > 0, got {config.timeout_s}.")
        format_command(config.command, {k: "x" for k in _VIDEO_FIELDS})
        self.config = config
        self.name = f"external-videos:{config.label}"

    def generate(self, observation: Observation, n: int, t: int, seed: int, ctx: StageContext | None = None) -> RolloutSet:
        """Run the command, read n videos, resample each to t frames and resize to the observation."""
        ctx = ctx or StageContext()
        if n < 1 or t < 1:
            raise ValueError(f"generate: n and t should be >= 1, got n={n}, t={t}.")
        cfg = self.config
        H, W = observation.rgb.shape[:2]
        with tempfile.TemporaryDirectory(prefix="emboalign-videos-") as tmp:
            image = os.path.join(tmp, "observation.png")
            cv2.imwrite(image, cv2.cvtColor(observation.rgb, cv2.COLOR_RGB2BGR))
            out_dir = os.path.join(tmp, "videos")
            os.makedirs(out_dir)
            values = {
                "image": image, "instruction": observation.instruction, "n": str(n), "t": str(t),
                "seed": str(int(seed)), "out_dir": out_dir, "width": str(W), "height": str(H),
            }
            argv = format_command(cfg.command, values)
            run_command(argv, timeout_s=cfg.timeout_s, ctx=ctx.sub(0.0, 0.9), cwd=cfg.cwd, label=self.name)
            paths = sorted(
                (p for p in Path(out_dir).rglob("*") if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES),
                key=lambda p: [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", str(p))],
            )
            if len(paths) < n:
                found = ", ".join(p.name for p in paths) or "none"
                raise ExternalCommandError(
                    f"{self.name}: asked for {n} videos, the command wrote {len(paths)} ({found}) "
                    f"with suffix {'/'.join(VIDEO_SUFFIXES)} into its output folder."
                )
            rollouts = []
            for i, p in enumerate(paths[:n]):
                ctx.check()
                try:
                    video, fps = read_video_file(p)
                except ValueError as e:
                    raise ExternalCommandError(f"{self.name}: {e}") from e
                native = cfg.fps or fps or 10.0
                frames = fit_to_observation(video, t, H, W)
                rollouts.append(make_rollout(i, frames, _resampled_fps(native, len(video), t), self.name))
                ctx.progress(0.9 + 0.1 * (i + 1) / n, f"read {p.name}")
        return RolloutSet(rollouts=tuple(rollouts), backend=self.name, seed=int(seed))
