"""The grasp stage (paper Sec. III-C): its backend Protocol and the stage functions.

A grasp backend takes an object's point cloud and returns the gripper pose T_world_grasp (AnyGrasp in
the paper). The embedded backend is `embedded.py` (an antipodal sampler); `contact_graspnet.py` adapts a
hand-installed Contact-GraspNet. The stage grasps the object of the constraint program's grasp
keypoint (`grasp_program_object`); `grasp_object` grasps any object of the observation.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Camera, ConstraintProgram, Grasp, Keypoints, Observation


class GraspError(ValueError):
    """No grasp could be found; the message says on which object and why."""


class GraspBackend(Protocol):
    """A grasp detector: the best gripper pose on one object's point cloud."""

    name: str

    def grasp(
        self, points: np.ndarray, normals: np.ndarray | None, object_name: str, ctx: StageContext | None
    ) -> Grasp:
        """points (P, 3) world, normals (P, 3) outward or None -> the best grasp on the object."""
        ...


def backproject_pixels(uv: np.ndarray, z: np.ndarray, camera: Camera) -> np.ndarray:
    """(n, 2) pixels (u = column, v = row) with (n,) depths in metres -> (n, 3) world points."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or z.shape != (uv.shape[0],):
        raise ValueError(f"Shapes should be uv (n, 2) and z (n,), got {uv.shape} and {z.shape}.")
    K = camera.K
    x = (uv[:, 0] - K[0, 2]) * z / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) * z / K[1, 1]
    p_cam = np.stack([x, y, z], axis=1)
    T = camera.T_world_cam
    return p_cam @ T[:3, :3].T + T[:3, 3]


def object_points(obs: Observation, instance_id: int) -> np.ndarray:
    """(P, 3) world points of one object: its mask pixels with valid depth, back-projected."""
    depth = np.asarray(obs.depth)
    masks = np.asarray(obs.instance_masks)
    if depth.shape != masks.shape:
        raise ValueError(f"obs.depth {depth.shape} and obs.instance_masks {masks.shape} should match.")
    sel = (masks == int(instance_id)) & np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(sel)
    return backproject_pixels(np.stack([u, v], axis=1), depth[v, u], obs.camera)


def grasp_object(backend: GraspBackend, obs: Observation, instance_id: int, ctx: StageContext | None = None) -> Grasp:
    """Run `backend` on one object of the observation (points from its mask and depth)."""
    if instance_id not in obs.instance_names:
        raise ValueError(
            f"instance_id {instance_id} is not in the observation; known: {sorted(obs.instance_names)}"
        )
    pts = object_points(obs, instance_id)
    return backend.grasp(pts, None, obs.instance_names[instance_id], ctx)


def grasp_program_object(backend: GraspBackend, observation: Observation, keypoints: Keypoints,
                         program: ConstraintProgram, ctx: StageContext | None = None) -> Grasp:
    """The grasp stage: a grasp on the object of the program's grasp keypoint.

    The object is named by its instance name in the observation (its id when it has none).
    """
    if program.grasp_keypoint is None:
        raise RuntimeError("the constraint program names no grasp keypoint")
    instance_id = int(keypoints.instance_ids[program.grasp_keypoint])
    points = object_points(observation, instance_id)
    return backend.grasp(points, None, observation.instance_names.get(instance_id, str(instance_id)), ctx)
