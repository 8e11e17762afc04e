"""The embedded observation: the simulated tabletop's camera renders frame 0 of the task's world."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.context import StageContext
from pipeline.core.types import Observation
from pipeline.sim import WorldSpec, make_world, observe


@dataclass(frozen=True)
class TabletopConfig:
    """Which tabletop world is observed, and the image size."""

    task: str = "stack"
    seed: int = 0  # seeds the world's object placement
    width: int = 320
    height: int = 240


class TabletopCamera:
    """The embedded tabletop's camera: the world of (task, seed) and its RGB-D image at frame 0.

    A given `world` of the same task and seed is kept (its size included), so that the stages that
    read the world (the embedded VLM, video model and executor) see the one that was observed.
    """

    name = "embedded:sim-tabletop"

    def __init__(self, config: TabletopConfig = TabletopConfig(), world: WorldSpec | None = None) -> None:
        if world is None or world.task != config.task or world.seed != config.seed:
            world = make_world(config.task, config.seed, config.width, config.height)
        self.world = world

    def observe(self, ctx: StageContext | None = None) -> Observation:
        """Frame 0 of the world: RGB, depth, instance masks and names, the instruction."""
        return observe(self.world)
