"""The rollouts stage (paper Eq. 1b): a video generative model proposes N candidate rollouts.

- `base.py`: the `VideoGenerator` Protocol and the stage function `propose_rollouts`.
- `embedded.py`: `EmbeddedVideoModel` (`EmbeddedVideoConfig`), the tabletop simulator's rollouts.
- `frames.py`: the rule every generator follows to fit its videos to the observation (crop, resize,
  resample to T frames; K unchanged).
- Real generators, one file each: `folder.py` (`FolderVideos`), `wan.py` (`WanI2VGenerator`),
  `command.py` (`ExternalCommandVideos`).

`BACKENDS` maps each `--video` name to where its class lives ("module:Class"); importing this package
loads no model.
"""

from pipeline.rollouts.base import VideoGenerator, propose_rollouts
from pipeline.rollouts.embedded import EmbeddedVideoConfig, EmbeddedVideoModel

BACKENDS: dict[str, str] = {
    "embedded": "pipeline.rollouts.embedded:EmbeddedVideoModel",
    "folder": "pipeline.rollouts.folder:FolderVideos",
    "wan": "pipeline.rollouts.wan:WanI2VGenerator",
    "command": "pipeline.rollouts.command:ExternalCommandVideos",
}

__all__ = ["BACKENDS", "EmbeddedVideoConfig", "EmbeddedVideoModel", "VideoGenerator", "propose_rollouts"]
