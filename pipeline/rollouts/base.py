"""The rollouts stage (paper Eq. 1b): its backend Protocol and the stage function.

A video generative model proposes N candidate rollouts from the observation and the instruction.
Implementations live beside this file, each with its config: `embedded.py` (the tabletop simulator's
rollouts), `folder.py` (a folder of videos), `wan.py` (diffusers Wan2.2 image-to-video) and `command.py`
(an external command). On an imported scene the embedded one has no world to render, so a real
generator is the only way to run the stage.
"""

from __future__ import annotations

from typing import Protocol

from pipeline.core.context import StageContext
from pipeline.core.types import Observation, RolloutSet


class VideoGenerator(Protocol):
    """Proposes N candidate rollouts of T frames from the observation and the instruction."""

    name: str

    def generate(self, observation: Observation, n: int, t: int, seed: int, ctx: StageContext) -> RolloutSet:
        """Every rollout resized to the observation (K unchanged) and resampled to t frames."""
        ...


def propose_rollouts(
    generator: VideoGenerator, observation: Observation, n: int, t: int, seed: int, ctx: StageContext
) -> RolloutSet:
    """The rollouts stage: N candidate rollouts of T frames from `generator`, conditioned on the observation."""
    return generator.generate(observation, n, t, seed, ctx)
