"""The depth-and-lifting stage (paper Sec. III-B, steps (ii)-(iv)): its backend Protocol and the stage function.

A video depth model gives relative depth for every frame of a rollout; `lift_rollout` calibrates it
on the observation's depth at frame 0 (alpha, beta), lifts the 2D tracks into the world, carries the
keypoints of every object whose rigid motion its support points fix (`rigid.py`, when the tracker
gives support tracks) and decides what every other keypoint that is no longer seen is doing
(`completion.py`).
"""

from __future__ import annotations

import inspect
from typing import Protocol

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Keypoints, Observation, Rollout, Track2D, Track3D
from pipeline.depth.completion import complete_tracks
from pipeline.depth.lifting import fit_affine, lift
from pipeline.depth.rigid import lift_rigid


class VideoDepth(Protocol):
    """A video depth backend: relative depth for every frame of one rollout.

    A backend may also take `reference_depth`, the observation's (H, W) depth at frame 0, to calibrate
    itself (a relative inverse-depth model); `lift_rollout` passes it to those that do.
    """

    name: str

    def estimate(self, rollout: Rollout, ctx: StageContext) -> np.ndarray:
        """Return (T, H, W) float32 relative depth; 0 where unknown."""
        ...


def lift_rollout(depth: VideoDepth, rollout: Rollout, track2d: Track2D, observation: Observation,
                 keypoints: Keypoints, ctx: StageContext) -> Track3D:
    """The depth stage on one rollout: estimate its depth, fit alpha, beta at frame 0, lift, complete.

    Args:
        depth: the video depth backend; `ctx` is its progress.
        rollout: the rollout.
        track2d: the keypoints' (T, K) 2D tracks in it.
        observation: its depth and camera calibrate and lift the tracks.
        keypoints: the instance of each keypoint (completion moves a hidden keypoint with its object).
    """
    estimate = depth.estimate
    if "reference_depth" in inspect.signature(estimate).parameters:
        # A relative (inverse) depth model calibrates itself on the observation's depth at frame 0
        # and ties the frames together; the affine fit below is then close to the identity.
        d_hat = estimate(rollout, ctx, reference_depth=observation.depth)
    else:
        d_hat = estimate(rollout, ctx)
    fit = fit_affine(d_hat[0], observation.depth)
    track3d = lift(track2d, d_hat, fit, observation.camera, backend=depth.name)
    calibrated = fit.alpha * d_hat + fit.beta
    # With a tracker's support points, each object's motion is fitted in 3D and carries its keypoints
    # (`rigid.py`); what is left is completed.
    return lift_rigid(track3d, track2d, calibrated, observation.depth, observation.instance_masks, keypoints.xyz,
                      keypoints.instance_ids, observation.camera, complete_tracks)
