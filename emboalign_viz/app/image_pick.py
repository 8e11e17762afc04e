"""Clicking a pixel of the observation image in the 3D view.

viser 1.1.1 reports no clicks on a GUI image, but it does report clicks on scene nodes, with the
ray in world coordinates. So the keypoints panel shows the annotated image in the scene, on the
observing camera's image plane `depth_m` in front of it (the picture the camera saw, where the camera
saw it), and turns a click ray into the pixel it hit.

The plane's frame follows OpenCV: x along u (right), y along v (down), z forward (away from the
camera); viser draws an image centred on its node with u along +x and v along +y, which is the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.types import Camera


@dataclass(frozen=True)
class ImagePlane:
    """Where the image is drawn: T_world_plane (centre of the image), its size in metres, the pixel grid."""

    T_world_plane: np.ndarray
    render_width: float
    render_height: float
    width: int
    height: int


def camera_image_plane(camera: Camera, depth_m: float = 0.12) -> ImagePlane:
    """The camera's image plane at `depth_m`: the image lands exactly where each pixel's ray crosses it."""
    K = np.asarray(camera.K, dtype=np.float64)
    W, H = int(camera.width), int(camera.height)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    centre_cam = np.array([(W / 2 - cx) / fx * depth_m, (H / 2 - cy) / fy * depth_m, depth_m])
    T_cam_plane = np.eye(4)
    T_cam_plane[:3, 3] = centre_cam
    T = np.asarray(camera.T_world_cam, dtype=np.float64) @ T_cam_plane
    return ImagePlane(T_world_plane=T, render_width=W * depth_m / fx, render_height=H * depth_m / fy,
                      width=W, height=H)


def pixel_from_ray(plane: ImagePlane, ray_origin, ray_direction) -> tuple[float, float] | None:
    """The (u, v) pixel a world ray hits on the drawn image, or None if it misses the image."""
    o = np.asarray(ray_origin, dtype=np.float64).reshape(3)
    d = np.asarray(ray_direction, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        return None
    R, t = plane.T_world_plane[:3, :3], plane.T_world_plane[:3, 3]
    o_l, d_l = R.T @ (o - t), R.T @ d
    if abs(d_l[2]) < 1e-12:
        return None  # parallel to the image
    s = -o_l[2] / d_l[2]
    if s < 0:
        return None  # the image is behind the ray
    p = o_l + s * d_l
    u = p[0] / plane.render_width * plane.width + plane.width / 2
    v = p[1] / plane.render_height * plane.height + plane.height / 2
    if not (0.0 <= u <= plane.width and 0.0 <= v <= plane.height):
        return None
    return float(u), float(v)
