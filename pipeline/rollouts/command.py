"""A video model run as an external command (LVP, a Wan2.1 fine-tune in its original format, a remote
job) that writes N videos into a folder; the rollouts are read back and fitted to the observation by
the rule of `frames.py`.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2

from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.model_io import ExternalCommandError, format_command, natural_path_key, run_command
from pipeline.core.types import Observation, RolloutSet
from pipeline.core.video import read_video_file
from pipeline.rollouts.frames import VIDEO_EXTENSIONS, fit_to_observation, make_rollout, resampled_fps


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


class ExternalCommandVideos:
    """`VideoGenerator` through an external command; one run makes all N videos."""

    def __init__(self, config: ExternalVideosConfig) -> None:
        if config.timeout_s <= 0:
            raise ValueError(f"ExternalVideosConfig.timeout_s should be > 0, got {config.timeout_s}.")
        format_command(config.command, {k: "x" for k in _VIDEO_FIELDS})
        self.config = config
        self.name = f"external-videos:{config.label}"

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "ExternalCommandVideos":
        """`--video command:TEMPLATE`: the command template (see `ExternalVideosConfig`)."""
        return cls(ExternalVideosConfig(command=arg))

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
                (p for p in Path(out_dir).rglob("*") if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS),
                key=natural_path_key,
            )
            if len(paths) < n:
                found = ", ".join(p.name for p in paths) or "none"
                raise ExternalCommandError(
                    f"{self.name}: asked for {n} videos, the command wrote {len(paths)} ({found}) "
                    f"with suffix {'/'.join(VIDEO_EXTENSIONS)} into its output folder."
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
                rollouts.append(make_rollout(i, frames, resampled_fps(native, len(video), t), self.name))
                ctx.progress(0.9 + 0.1 * (i + 1) / n, f"read {p.name}")
        return RolloutSet(rollouts=tuple(rollouts), backend=self.name, seed=int(seed))
