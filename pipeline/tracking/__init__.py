"""The tracking stage (paper Sec. III-B, step (i)): the keypoints followed in 2D through a rollout.

- `base.py`: the `Tracker` Protocol and the stage function `track_rollout`.
- `embedded.py`: `LucasKanadeTracker` (`LKConfig`), OpenCV's pyramidal Lucas-Kanade with checks.
- `cotracker3.py`: `CoTracker3` (`CoTrackerConfig`), the paper's tracker (CC BY-NC 4.0).

`BACKENDS` maps each `--tracker` name to where its class lives ("module:Class"); importing this package
loads no model.
"""

from pipeline.tracking.base import Tracker, track_rollout
from pipeline.tracking.embedded import LKConfig, LucasKanadeTracker

BACKENDS: dict[str, str] = {
    "embedded": "pipeline.tracking.embedded:LucasKanadeTracker",
    "cotracker3": "pipeline.tracking.cotracker3:CoTracker3",
}

__all__ = ["BACKENDS", "LKConfig", "LucasKanadeTracker", "Tracker", "track_rollout"]
