"""Drawing the Nova 2: link meshes for the 3D scene, and the arm projected into the camera image.

The meshes are the model's collision capsules (`pipeline.robot.model.LINK_CAPSULES`), built once in
each link's frame, so following the robot is only a pose update per link. The projection draws the
same capsules over the observation image with the session's camera-to-robot calibration: if the drawn
arm does not sit on the arm in a real camera image, the calibration is off (check before dispatching).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import trimesh

from pipeline.core.types import Camera
from pipeline.robot.model import LINK_CAPSULES

ROBOT_RGB = (70, 130, 220)
GRIPPER_RGB = (200, 200, 210)
# The gripper as a box in the TCP frame (wrist to fingertips), matching plan.PlanConfig's defaults.
GRIPPER_HALF_EXTENTS = (0.06, 0.025, 0.086)
GRIPPER_CENTRE_TCP = (0.0, 0.0, -0.08)


def _capsule(p0: np.ndarray, p1: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    axis = p1 - p0
    h = float(np.linalg.norm(axis))
    mesh = trimesh.creation.capsule(height=max(h, 1e-4), radius=r, count=[10, 10])
    z = axis / h if h > 1e-9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], 1)
    v = (np.asarray(mesh.vertices) - [0, 0, h / 2]) @ R.T + (p0 + p1) / 2  # trimesh centres the capsule
    return v.astype(np.float32), np.asarray(mesh.faces, dtype=np.int32)


@lru_cache(maxsize=1)
def link_meshes() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{link name: (vertices, faces)} in the link's own frame, one mesh per link (its capsules merged)."""
    out: dict[str, list] = {}
    for name, a, b, r in LINK_CAPSULES:
        out.setdefault(name, []).append(_capsule(np.array(a), np.array(b), r))
    meshes = {}
    for name, parts in out.items():
        vs, fs, n = [], [], 0
        for v, f in parts:
            vs.append(v)
            fs.append(f + n)
            n += len(v)
        meshes[name] = (np.concatenate(vs), np.concatenate(fs))
    return meshes


def project_points(camera: Camera, T_world_base: np.ndarray, p_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and camera z (N,) of base-frame points."""
    p_world = p_base @ T_world_base[:3, :3].T + T_world_base[:3, 3]
    T_cam_world = np.linalg.inv(np.asarray(camera.T_world_cam, dtype=np.float64))
    pc = p_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2]
    uv = (pc @ np.asarray(camera.K).T)[:, :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[:, None]
    return uv, z


def project_robot(rgb: np.ndarray, camera: Camera, model, q: np.ndarray,
                  T_world_base: np.ndarray | None = None, alpha: float = 0.55) -> np.ndarray:
    """The observation image with the arm at joints `q` drawn over it (capsules as thick lines, TCP cross)."""
    T_world_base = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
    img = np.ascontiguousarray(rgb[..., :3]).copy()
    over = img.copy()
    p0, p1, radii, _ = model.collision_capsules(q)
    uv0, z0 = project_points(camera, T_world_base, p0)
    uv1, z1 = project_points(camera, T_world_base, p1)
    fx = float(camera.K[0, 0])
    for k in np.argsort(-(z0 + z1)):  # far to near
        if min(z0[k], z1[k]) <= 0.02:
            continue  # behind (or at) the camera
        width = max(2, int(round(2 * radii[k] * fx / max(0.5 * (z0[k] + z1[k]), 1e-3))))
        a = tuple(int(round(c)) for c in np.clip(uv0[k], -1e4, 1e4))
        b = tuple(int(round(c)) for c in np.clip(uv1[k], -1e4, 1e4))
        cv2.line(over, a, b, ROBOT_RGB, width, cv2.LINE_AA)
    tcp = model.fk(q)[:3, 3][None]
    uv_t, z_t = project_points(camera, T_world_base, tcp)
    if z_t[0] > 0.02:
        cv2.drawMarker(over, tuple(int(round(c)) for c in np.clip(uv_t[0], -1e4, 1e4)), (255, 220, 0),
                       cv2.MARKER_CROSS, 14, 2)
    return cv2.addWeighted(over, alpha, img, 1 - alpha, 0)
