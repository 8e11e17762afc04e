"""The tracking stage (paper Sec. III-B, step (i)): the keypoints followed in 2D through a rollout.

- `base.py`: the `Tracker` Protocol and the stage function `track_rollout`.
- `embedded.py`: `LucasKanadeTracker` (`LKConfig`), OpenCV's pyramidal Lucas-Kanade with checks.
- `rigid.py`: `RigidSupportTracker` (`RigidSupportConfig`), the embedded backend: LK on many support
  points per instance, each instance's rigid motion fitted per frame (RANSAC PnP on the observation's
  depth), checked against the object's own pixels (`photometric.py`), and carrying its keypoints;
  `former_tracker()` is the same without the dense check, as sessions tracked before it name it.
- `cotracker3.py`: `CoTracker3` (`CoTrackerConfig`), the paper's tracker (CC BY-NC 4.0).

`BACKENDS` maps each `--tracker` name to where its class lives ("module:Class"); importing this package
loads no model.
"""

from pipeline.tracking.base import Tracker, track_rollout
from pipeline.tracking.embedded import LKConfig, LucasKanadeTracker
from pipeline.tracking.rigid import FORMER_NAME as FORMER_TRACKER_NAME
from pipeline.tracking.rigid import RigidSupportConfig, RigidSupportTracker, former_tracker

BACKENDS: dict[str, str] = {
    "embedded": "pipeline.tracking.rigid:RigidSupportTracker",
    "cotracker3": "pipeline.tracking.cotracker3:CoTracker3",
}

__all__ = ["BACKENDS", "FORMER_TRACKER_NAME", "LKConfig", "LucasKanadeTracker", "RigidSupportConfig",
           "RigidSupportTracker", "Tracker", "former_tracker", "track_rollout"]
