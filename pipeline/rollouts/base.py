"""Backends that make what the embedded tabletop makes for itself on a real scene: candidate rollout
videos (a video generative model) and the constraint program (a VLM).

The stage graph (`pipeline.graph.trial.Trial`) uses `Backends.video` for the rollouts stage and
`Backends.vlm` for the constraints stage whenever they are set (on an imported scene they are the
only way to run those stages). Implementations live beside their config: `pipeline/video_backends.py`
(a folder of videos, diffusers image-to-video, an external command) and `pipeline/vlm.py` (an
OpenAI-compatible chat client).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from pipeline.core.context import StageContext
from pipeline.core.types import Keypoints, Observation, RolloutSet


class VideoGenerator(Protocol):
    """Proposes N candidate rollouts of T frames from the observation and the instruction."""

    name: str

    def generate(self, observation: Observation, n: int, t: int, seed: int, ctx: StageContext) -> RolloutSet:
        """Every rollout resized to the observation (K unchanged) and resampled to t frames."""
        ...


@dataclass(frozen=True)
class VlmAnswer:
    """What a VLM wrote: the program source and how it came about (stored with the program)."""

    source: str
    metadata: dict[str, Any] = field(default_factory=dict)  # prompt, raw answer, model, parse errors, ...


class ConstraintWriter(Protocol):
    """Writes a constraint program from the annotated keypoint image and the instruction."""

    name: str

    def write(self, observation: Observation, keypoints: Keypoints, ctx: StageContext) -> VlmAnswer:
        ...
