"""The embedded video model: the simulated tabletop's scripted rollouts, encoded like a VGM's output.

The simulator renders N rollouts of the task with injected, labelled defects (`pipeline.sim`); each
is encoded to mp4 and decoded again, so that the pipeline consumes the codec's frames as it would a
real model's. The ground truth of the rollouts (`SimPrivate`: defect labels, poses) is kept on the
generator as `private`, for evaluation and for the embedded depth backend; no stage decides on it.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.context import StageContext
from pipeline.core.types import Observation, Rollout, RolloutSet
from pipeline.core.video import decode_mp4, encode_mp4
from pipeline.sim import SimPrivate, WorldSpec, generate_rollouts


@dataclass(frozen=True)
class EmbeddedVideoConfig:
    """How the simulator's rollouts are handed over."""

    fps: float = 16.0  # frame rate of the encoded videos


class EmbeddedVideoModel:
    """Embedded stand-in for a video generative model: the tabletop simulator's rollouts of `world`."""

    name = "embedded:sim-vgm"

    def __init__(self, world: WorldSpec, config: EmbeddedVideoConfig = EmbeddedVideoConfig()) -> None:
        self.world = world
        self.config = config
        self.private: SimPrivate | None = None  # ground truth of the last generated set

    def generate(self, observation: Observation, n: int, t: int, seed: int, ctx: StageContext) -> RolloutSet:
        """`n` rollouts of `t` frames; the same (world, n, t, seed) gives the same frames bit for bit.

        The world, not the observation, is rendered: it is the world the observation shows.
        """
        raw, self.private = generate_rollouts(self.world, n=n, t=t, seed=seed, ctx=ctx.sub(0, 0.8))
        fps = self.config.fps
        rollouts = []
        for i, frames in enumerate(raw):
            ctx.check()
            data = encode_mp4(frames, fps)
            rollouts.append(Rollout(index=i, frames=decode_mp4(data), fps=fps, backend=self.name, video_mp4=data))
            ctx.progress(0.8 + 0.2 * (i + 1) / len(raw), f"encoded rollout {i + 1}/{len(raw)}")
        return RolloutSet(rollouts=tuple(rollouts), backend=self.name, seed=seed)
