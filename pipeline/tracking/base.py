"""The tracking stage (paper Sec. III-B, step (i)): its backend Protocol and the stage function.

The paper tracks with CoTracker (`cotracker3.py`); the embedded backend is OpenCV's Lucas-Kanade
(`embedded.py`) on rigid support points, each object's motion fitted per frame (`rigid.py`). The stage
graph tracks one rollout at a time, in the order selection asks for them.
"""

from __future__ import annotations

import inspect
from typing import Protocol

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Keypoints, Observation, Rollout, Track2D


class Tracker(Protocol):
    """A point tracker: follows query points given at frame 0 through one rollout."""

    name: str

    def track(
        self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext, *, support_mask: np.ndarray | None = None
    ) -> Track2D:
        """Track (K, 2) query pixels from frame 0; returns (T, K) tracks.

        `support_mask` is an optional (H, W) int instance-id image of frame 0 (the observation's
        masks, as CoTracker takes a segmentation mask for its support grid): a tracker may track
        extra support points on each instance to keep the queries on that instance.
        """
        ...


def track_rollout(tracker: Tracker, rollout: Rollout, keypoints: Keypoints, observation: Observation,
                  ctx: StageContext) -> Track2D:
    """The tracking stage on one rollout: the keypoints from frame 0, with the observation's instance
    masks as the tracker's support (and the observation itself, its depth and camera, for a tracker
    whose `track` takes `observation`)."""
    if "observation" in inspect.signature(tracker.track).parameters:
        return tracker.track(rollout, keypoints.uv, ctx, support_mask=observation.instance_masks,
                             observation=observation)
    return tracker.track(rollout, keypoints.uv, ctx, support_mask=observation.instance_masks)
