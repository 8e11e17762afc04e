"""From lifted keypoints to the spatial score of Eq. 4: the program evaluated on every lifted rollout.

`rollout_costs` evaluates the program on every lifted (and completed, `pipeline.depth.completion`)
rollout in one sandbox round trip; `grasped_mask` says which keypoints move with the gripper.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from pipeline.core.types import ConstraintProgram, RolloutCost, Track3D
from pipeline.selection.eq5 import rollout_end_effector


def grasped_mask(program: ConstraintProgram, instance_ids: np.ndarray) -> np.ndarray:
    """(K,) bool: the keypoints on the object the program grasps (its grasp keypoint's object)."""
    ids = np.asarray(instance_ids)
    g = program.grasp_keypoint
    if g is None or not (0 <= g < ids.shape[0]):
        return np.zeros(ids.shape[0], dtype=bool)
    return ids == ids[g]


class Evaluates(Protocol):
    """What `rollout_costs` needs of the sandbox."""

    def evaluate(self, program, ee, keypoints, grasped):
        """(B, C) constraint values of `program` at B end-effector positions and keypoint sets."""
        ...


def rollout_costs(
    sandbox: Evaluates,
    program: ConstraintProgram,
    tracks: list[Track3D],
    instance_ids: np.ndarray,
    mask: np.ndarray,
    spatial_cost,
) -> list[RolloutCost]:
    """Eq. 4 for every given lifted rollout, in one sandbox round trip.

    Args:
        sandbox: the constraint sandbox (anything with `evaluate(program, ee, keypoints, grasped)`).
        program: the constraint program.
        tracks: lifted (and completed) tracks, each (T, K, 3).
        instance_ids: (K,) object of each keypoint.
        mask: (T, C) scope mask.
        spatial_cost: `pipeline.constraints.spatial_cost`.
    """
    if not tracks:
        return []
    grasped = grasped_mask(program, instance_ids)
    T = tracks[0].xyz.shape[0]
    ee = np.concatenate(
        [rollout_end_effector(tr.xyz, program.grasp_keypoint, instance_ids) for tr in tracks]
    )
    kps = np.concatenate([tr.xyz for tr in tracks])
    res = sandbox.evaluate(program, ee, kps, grasped)
    out = []
    for i, tr in enumerate(tracks):
        values = res.values[i * T : (i + 1) * T]
        cost = spatial_cost(program, values, mask, rollout=tr.rollout)
        if res.errors:
            errors = dict(cost.errors)
            errors.update(res.errors)
            cost = RolloutCost(
                rollout=cost.rollout,
                total=cost.total,
                per_constraint=cost.per_constraint,
                values=cost.values,
                violations=cost.violations,
                errors=errors,
            )
        out.append(cost)
    return out
