"""An external video-depth command (RollingDepth, Video Depth Anything, ...) as a depth backend.

Video depth models are temporally consistent, so frames are not re-tied: with kind "inverse" and a
reference depth, one inverse-depth affine fitted on frame 0 calibrates every frame
(`pipeline.depth.calibration`).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.model_io import ExternalCommandError, format_command, natural_path_key, run_command
from pipeline.core.types import Rollout
from pipeline.core.video import encode_mp4
from pipeline.depth.calibration import DepthEstimate, inverse_video_to_depth


@dataclass(frozen=True)
class ExternalDepthConfig:
    """A video-depth model run as a command; it must write per-frame depth files into {out_dir}.

    The template may use {video} (an mp4 of the rollout), {frames_dir} (its frames as PNGs
    00000.png ...), {out_dir} (an empty folder) and {index} (the rollout index). Examples:
    `python run.py --input_video {video} --output_dir {out_dir} --encoder vits --save_npz` (Video
    Depth Anything, kind "inverse") or `python run_video.py -i {video} -o {out_dir} -p fast
    --save-npy true` (RollingDepth, kind "depth"), each run from its own checkout (`cwd`).
    """

    command: str
    kind: str = "depth"  # "depth" (larger = farther) or "inverse" (disparity, larger = nearer)
    label: str = "external"  # shown in the backend name: "external-depth:<label>"
    timeout_s: float = 3600.0
    png_scale: float = 1.0  # a 16-bit PNG value times this is the depth (0.001 for millimetres)
    cwd: str | None = None  # working directory of the command (its checkout)
    max_depth_m: float = 50.0
    trim: float = 0.4


_DEPTH_SUFFIXES = (".npy", ".npz", ".png")


class ExternalVideoDepth:
    """`VideoDepth` through an external command, one run per rollout, read back from files.

    Video depth models are temporally consistent, so frames are not re-tied: with kind "inverse"
    and a reference depth, one inverse-depth affine fitted on frame 0 calibrates every frame.
    """

    def __init__(self, config: ExternalDepthConfig) -> None:
        if config.kind not in ("depth", "inverse"):
            raise ValueError(f"ExternalDepthConfig.kind should be 'depth' or 'inverse', got {config.kind!r}.")
        if config.timeout_s <= 0:
            raise ValueError(f"ExternalDepthConfig.timeout_s should be > 0, got {config.timeout_s}.")
        format_command(config.command, {k: "x" for k in ("video", "frames_dir", "out_dir", "index")})
        self.config = config
        self.name = f"external-depth:{config.label}"

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "ExternalVideoDepth":
        """`--depth command:TEMPLATE`: the command template (see `ExternalDepthConfig`)."""
        return cls(ExternalDepthConfig(command=arg))

    def estimate(
        self,
        rollout: Rollout,
        ctx: StageContext | None = None,
        reference_depth: np.ndarray | None = None,
        static_mask: np.ndarray | None = None,
    ) -> np.ndarray:
        """(T, H, W) float32 depth; calibrated metres for kind "inverse" with `reference_depth`.

        `static_mask` is accepted for the same call as `DepthAnythingV2Depth` and not used.
        """
        return self.estimate_detailed(rollout, ctx, reference_depth).depth

    def estimate_detailed(
        self, rollout: Rollout, ctx: StageContext | None = None, reference_depth: np.ndarray | None = None
    ) -> DepthEstimate:
        """`estimate` with how the depth was calibrated (the `DepthEstimate`)."""
        ctx = ctx or StageContext()
        frames = np.asarray(rollout.frames)
        T, H, W = frames.shape[:3]
        cfg = self.config
        with tempfile.TemporaryDirectory(prefix="emboalign-depth-") as tmp:
            video = os.path.join(tmp, f"rollout_{rollout.index:03d}.mp4")
            with open(video, "wb") as f:
                f.write(rollout.video_mp4 or encode_mp4(frames, rollout.fps or 10.0))
            frames_dir = os.path.join(tmp, "frames")
            out_dir = os.path.join(tmp, "out")
            os.makedirs(out_dir)
            if "{frames_dir}" in cfg.command:
                os.makedirs(frames_dir)
                for t, fr in enumerate(frames):
                    cv2.imwrite(os.path.join(frames_dir, f"{t:05d}.png"), cv2.cvtColor(fr, cv2.COLOR_RGB2BGR))
            argv = format_command(
                cfg.command, {"video": video, "frames_dir": frames_dir, "out_dir": out_dir, "index": str(rollout.index)}
            )
            run_command(argv, timeout_s=cfg.timeout_s, ctx=ctx.sub(0.0, 0.9), cwd=cfg.cwd, label=self.name)
            raw = read_depth_files(out_dir, (H, W), png_scale=cfg.png_scale, label=self.name)
        if raw.shape[0] != T:
            raw = raw[np.rint(np.linspace(0, raw.shape[0] - 1, T)).astype(int)]
        if cfg.kind == "depth":
            depth = np.where(np.isfinite(raw) & (raw > 0), raw, 0.0).astype(np.float32)
            return DepthEstimate(depth=depth, raw=raw, tie=None, calibration=None, backend=self.name)
        return inverse_video_to_depth(
            raw, reference_depth, tie=False, trim=cfg.trim, max_depth_m=cfg.max_depth_m, backend=self.name
        )


def read_depth_files(out_dir: str, size_hw: tuple[int, int], *, png_scale: float = 1.0, label: str = "depth") -> np.ndarray:
    """Read what a video-depth command wrote: (T, H, W) float32 resized to `size_hw`.

    Accepted, searched recursively: one .npy / .npz holding a (T, h, w) stack, or one 2D file per
    frame (.npy, or 16-bit single-channel .png times `png_scale`), in natural sort order. When both
    .npy and .png frames exist the .npy are used (tools often write coloured previews as PNG).
    """
    H, W = size_hw
    root = Path(out_dir)
    files = {s: sorted((p for p in root.rglob(f"*{s}") if p.is_file()), key=natural_path_key) for s in _DEPTH_SUFFIXES}
    arrays: list[np.ndarray] = []
    loaded = {p: _load_array(p) for p in files[".npy"] + files[".npz"]}
    stacks = [p for p, a in loaded.items() if a.ndim == 3]
    if stacks:
        if len(stacks) > 1:
            raise ExternalCommandError(f"{label}: found {len(stacks)} (T, H, W) stacks in the output ({stacks[0].name}, ...); expected one.")
        arrays = list(loaded[stacks[0]])
    elif files[".npy"]:
        arrays = [loaded[p] for p in files[".npy"]]
    elif files[".png"]:
        for p in files[".png"]:
            a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if a is None or a.ndim != 2 or a.dtype != np.uint16:
                what = "unreadable" if a is None else f"{a.dtype} with shape {a.shape}"
                raise ExternalCommandError(
                    f"{label}: {p.name} is {what}; depth PNGs must be 16-bit single-channel (or write .npy)."
                )
            arrays.append(a.astype(np.float32) * png_scale)
    if not arrays:
        listing = ", ".join(sorted(p.name for p in root.rglob("*"))[:10]) or "nothing"
        raise ExternalCommandError(f"{label}: the command wrote no depth files (.npy, .npz, 16-bit .png) to its output folder; found: {listing}.")
    out = np.empty((len(arrays), H, W), dtype=np.float32)
    for t, a in enumerate(arrays):
        a = np.asarray(a, dtype=np.float32)
        if a.ndim != 2:
            raise ExternalCommandError(f"{label}: frame {t} has shape {a.shape}; expected a 2D depth map.")
        out[t] = a if a.shape == (H, W) else cv2.resize(a, (W, H), interpolation=cv2.INTER_LINEAR)
    return out


def _load_array(p: Path) -> np.ndarray:
    if p.suffix == ".npz":
        with np.load(p) as z:
            keys = list(z.keys())
            if len(keys) != 1:
                raise ExternalCommandError(f"{p.name} holds {len(keys)} arrays ({', '.join(keys[:5])}); expected one.")
            return np.asarray(z[keys[0]])
    return np.load(p, allow_pickle=False)
