"""Evaluation-only ground truth derived from `SimPrivate`: where proposed keypoints really go.

Used by tests and evaluation (e.g. to measure a tracker); the pipeline never calls it.
"""

from __future__ import annotations

import numpy as np

from pipeline.core.types import Keypoints
from pipeline.sim import _geometry as geo
from pipeline.sim._rollouts import SimPrivate
from pipeline.sim._world import WorldSpec


def keypoint_tracks(world: WorldSpec, private: SimPrivate, i: int, keypoints: Keypoints,
                    depth: np.ndarray | None = None) -> np.ndarray:
    """(T, K, 3) world positions of each keypoint in rollout i, riding on its object's true pose.

    A keypoint whose object has vanished (the disappearance defect) is what depth lifting would
    give: the rendered surface behind it along the camera ray (needs `depth`, (T, H, W), else it
    is put on the table plane along the ray).
    """
    truth = private.rollouts[i]
    cam = world.camera
    T_cw = geo.inv_pose(cam.T_world_cam)
    Tn = truth.poses.shape[1]
    out = np.zeros((Tn, keypoints.count, 3))
    for k in range(keypoints.count):
        if keypoints.object_names[k] not in world.object_names:  # a mark painted on the table: it stays put
            out[:, k] = keypoints.xyz[k]
            continue
        m = world.index(keypoints.object_names[k])
        T0 = truth.poses[m, 0]
        A0 = truth.deform[m, 0]
        loc = np.linalg.solve(A0, (geo.inv_pose(T0) @ np.append(keypoints.xyz[k], 1.0))[:3])
        for t in range(Tn):
            T = truth.poses[m, t]
            p = T[:3, :3] @ (truth.deform[m, t] @ loc) + T[:3, 3]
            if not truth.visible[m, t]:
                pc = geo.apply(T_cw, p[None])[0]
                u = cam.K[0, 0] * pc[0] / pc[2] + cam.K[0, 2]
                v = cam.K[1, 1] * pc[1] / pc[2] + cam.K[1, 2]
                ray = cam.T_world_cam[:3, :3] @ np.array([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], 1.0])
                o = cam.T_world_cam[:3, 3]
                if depth is not None:
                    ui, vi = int(np.clip(round(u), 0, cam.width - 1)), int(np.clip(round(v), 0, cam.height - 1))
                    z = float(depth[t, vi, ui])
                else:
                    z = -o[2] / ray[2]
                p = o + z * ray
            out[t, k] = p
    return out
