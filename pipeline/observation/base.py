"""The observation stage's backend Protocol and the stage function: the RGB-D image the trial starts from.

A source gives one `Observation`: RGB, metric depth, the camera (K and T_world_cam), instance masks and
the instruction. The embedded tabletop renders one (`embedded.py`); a real scene is read from files
earlier (`files.py`, `load_scene`) and handed to the trial as an `ImportedScene`.
"""

from __future__ import annotations

from typing import Protocol

from pipeline.core.context import StageContext
from pipeline.core.types import Observation


class SceneSource(Protocol):
    """Where the observation comes from: a camera, or files read before the trial started."""

    name: str

    def observe(self, ctx: StageContext) -> Observation:
        """The observation; its `backend` field names who made it."""
        ...


def observe_scene(source: SceneSource, ctx: StageContext) -> Observation:
    """The observation stage: the observation `source` gives."""
    return source.observe(ctx)
