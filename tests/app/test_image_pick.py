"""Clicking the observation image in the 3D view: the click ray gives back the pixel it hit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from emboalign_viz.app.image_pick import camera_image_plane, pixel_from_ray
from pipeline.core.types import Camera


def _camera() -> Camera:
    K = np.array([[343.1, 0, 158.7], [0, 341.9, 121.4], [0, 0, 1]])

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [-2.3, 0.4, 0.9]).as_matrix()
    T[:3, 3] = [0.84, 0.02, 0.50]
    return Camera(K=K, T_world_cam=T, width=320, height=240)


def test_a_ray_through_a_pixel_from_the_camera_hits_that_pixel():
    cam = _camera()
    plane = camera_image_plane(cam, depth_m=0.12)
    rng = np.random.default_rng(0)
    for u, v in rng.uniform([0, 0], [320, 240], size=(50, 2)):
        d_cam = np.linalg.inv(cam.K) @ np.array([u, v, 1.0])
        d = cam.T_world_cam[:3, :3] @ d_cam
        got = pixel_from_ray(plane, cam.T_world_cam[:3, 3], d * 7.3)  # any length of direction
        assert got is not None
        assert got == pytest.approx((u, v), abs=1e-6)


def test_a_ray_from_elsewhere_hits_the_pixel_under_it():
    """The viewer's camera is not the observing camera: the click ray comes from behind and aside."""
    cam = _camera()
    plane = camera_image_plane(cam, depth_m=0.2)
    u, v = 40.0, 200.0
    p_world = cam.T_world_cam[:3, :3] @ (np.linalg.inv(cam.K) @ np.array([u, v, 1.0]) * 0.2) + cam.T_world_cam[:3, 3]
    eye = cam.T_world_cam[:3, 3] + np.array([0.3, -0.2, 0.25])
    assert pixel_from_ray(plane, eye, p_world - eye) == pytest.approx((u, v), abs=1e-6)
    # Looking away from the image, or past its edge, hits nothing.
    assert pixel_from_ray(plane, eye, eye - p_world) is None
    right = cam.T_world_cam[:3, 0]
    assert pixel_from_ray(plane, cam.T_world_cam[:3, 3], cam.T_world_cam[:3, 2] + 5 * right) is None
    assert pixel_from_ray(plane, [np.nan, 0, 0], [1, 0, 0]) is None


def test_plane_size_matches_the_field_of_view():
    cam = _camera()
    plane = camera_image_plane(cam, depth_m=0.5)
    assert plane.render_width == pytest.approx(320 * 0.5 / 343.1)
    assert plane.render_height == pytest.approx(240 * 0.5 / 341.9)
