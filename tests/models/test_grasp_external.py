"""The Contact-GraspNet adapter hook: its gripper-base frame converted to our TCP frame, with a
stand-in predictor that builds grasps the way Contact-GraspNet's `build_6d_grasps` does."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from pipeline.core.geometry import invert_pose, is_rotation, make_pose, rotvec_to_matrix, transform_points
from pipeline.grasp.base import GraspError
from pipeline.grasp.contact_graspnet import (
    CGN_GRIPPER_DEPTH,
    ContactGraspNetAdapter,
    ContactGraspNetConfig,
    cgn_to_tcp,
    load_entry_point,
    tcp_to_cgn,
)

# The camera 0.6 m above the table looking down (OpenCV axes: z forward = world -z), tilted a bit.
T_WORLD_CAM = make_pose(rotvec_to_matrix(np.array([np.pi, 0.0, 0.0])) @ rotvec_to_matrix(np.array([0.2, -0.1, 0.3])),
                        np.array([0.4, 0.05, 0.6]))


def box_points(centre=(0.45, 0.1, 0.03), size=(0.04, 0.06, 0.06), n: int = 600) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.asarray(centre) + (rng.random((n, 3)) - 0.5) * np.asarray(size)


def cgn_grasp(contact: np.ndarray, base_dir: np.ndarray, approach: np.ndarray, width: float, depth: float = CGN_GRIPPER_DEPTH) -> np.ndarray:
    """Contact-GraspNet's construction: R = [base, approach x base, approach], t = c + w/2 b - d a."""
    b = base_dir / np.linalg.norm(base_dir)
    a = approach - (approach @ b) * b
    a /= np.linalg.norm(a)
    R = np.stack([b, np.cross(a, b), a], axis=1)
    return make_pose(R, contact + 0.5 * width * b - depth * a)


def stand_in(widths: bool = True):
    """Predicts in the camera frame: two grasps on the box, the better one closing across its x."""
    def predict(points_cam: np.ndarray):
        assert points_cam.dtype == np.float32 and points_cam.shape[1] == 3
        c_world = transform_points(T_WORLD_CAM, points_cam.astype(np.float64)).mean(axis=0)
        R_cam_world = invert_pose(T_WORLD_CAM)[:3, :3]
        down = R_cam_world @ np.array([0.0, 0.0, -1.0])
        across = R_cam_world @ np.array([1.0, 0.0, 0.0])
        c_cam = transform_points(invert_pose(T_WORLD_CAM), c_world[None])[0]
        good = cgn_grasp(c_cam - 0.02 * across, across, down, 0.04)  # contact on the -x face
        other = cgn_grasp(c_cam - 0.03 * (R_cam_world @ np.array([0.0, 1.0, 0.0])), R_cam_world @ np.array([0.0, 1.0, 0.0]), down, 0.06)
        grasps = np.stack([other, good]).astype(np.float32)
        return (grasps, np.array([0.4, 0.9]), np.array([0.06, 0.04])) if widths else (grasps, np.array([0.4, 0.9]))
    return predict


def test_cgn_base_pose_becomes_the_fingertip_midpoint() -> None:
    c = np.array([0.1, 0.2, 0.3])
    T = cgn_grasp(c, np.array([1.0, 0, 0]), np.array([0, 0, -1.0]), 0.05)
    tcp = cgn_to_tcp(T[None])[0]
    np.testing.assert_allclose(tcp[:3, 3], c + [0.025, 0, 0], atol=1e-12)  # midway between the contacts
    np.testing.assert_allclose(tcp[:3, :3], T[:3, :3])  # axes: x closing, z approach, y = z x x
    np.testing.assert_allclose(tcp[:3, 1], np.cross(tcp[:3, 2], tcp[:3, 0]), atol=1e-12)
    np.testing.assert_allclose(tcp_to_cgn(tcp[None])[0], T, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        cgn_to_tcp(np.eye(4))


def test_adapter_returns_the_best_grasp_as_a_world_tcp_pose() -> None:
    pts = box_points()
    adapter = ContactGraspNetAdapter(
        ContactGraspNetConfig(T_world_input=tuple(map(tuple, T_WORLD_CAM)), label="stand-in"), predictor=stand_in()
    )
    g = adapter.grasp(pts, None, "green_block")
    assert g.backend == "external-grasp:stand-in" and g.object_name == "green_block"
    assert g.width == pytest.approx(0.04) and g.quality == pytest.approx(0.9) and g.candidates == 2
    R = g.T_world_grasp[:3, :3]
    assert is_rotation(R)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-6)  # approach: down
    np.testing.assert_allclose(np.abs(R[:, 0]), [1, 0, 0], atol=1e-6)  # closing: across the box's x
    np.testing.assert_allclose(g.T_world_grasp[:3, 3], pts.mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(g.contacts.mean(axis=0), pts.mean(axis=0), atol=1e-5)
    assert np.linalg.norm(g.contacts[1] - g.contacts[0]) == pytest.approx(0.04)


def test_adapter_filters_by_width_and_score() -> None:
    pts = box_points()
    cfg = ContactGraspNetConfig(T_world_input=tuple(map(tuple, T_WORLD_CAM)), max_width=0.05)
    assert ContactGraspNetAdapter(cfg, stand_in()).grasp(pts, None, "b").width == pytest.approx(0.04)
    no_widths = ContactGraspNetAdapter(ContactGraspNetConfig(T_world_input=cfg.T_world_input, default_width=0.07), stand_in(False))
    assert no_widths.grasp(pts, None, "b").width == pytest.approx(0.07)
    strict = ContactGraspNetAdapter(ContactGraspNetConfig(T_world_input=cfg.T_world_input, min_score=0.95), stand_in())
    with pytest.raises(GraspError, match="none with score >= 0.95"):
        strict.grasp(pts, None, "b")


def test_adapter_checks_shapes_and_what_the_predictor_returns() -> None:
    a = ContactGraspNetAdapter(ContactGraspNetConfig(), predictor=lambda p: np.zeros((1, 4, 4)))
    with pytest.raises(ValueError, match="should return"):
        a.grasp(box_points(), None, "b")
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        a.grasp(np.zeros((10, 2)), None, "b")
    b = ContactGraspNetAdapter(ContactGraspNetConfig(), predictor=lambda p: (np.tile(np.eye(4), (3, 1, 1)), np.ones(2)))
    with pytest.raises(ValueError, match="3 grasps, 2 scores"):
        b.grasp(box_points(), None, "b")
    with pytest.raises(ValueError, match="give a predictor"):
        ContactGraspNetAdapter(ContactGraspNetConfig())


def test_entry_points_load_from_a_file_or_a_module(tmp_path) -> None:
    f = tmp_path / "my_cgn.py"
    f.write_text(textwrap.dedent(
        """
        import numpy as np
        def predict(points):
            T = np.eye(4); T[:3, 3] = points.mean(axis=0) - [0, 0, 0.1034]
            return T[None], np.array([0.5])
        """
    ))
    adapter = ContactGraspNetAdapter(ContactGraspNetConfig(entry_point=f"{f}:predict"))
    g = adapter.grasp(box_points(), None, "b")
    np.testing.assert_allclose(g.T_world_grasp[:3, 3], box_points().mean(axis=0), atol=1e-6)
    assert load_entry_point("pipeline.grasp.contact_graspnet:cgn_to_tcp") is cgn_to_tcp
    with pytest.raises(ValueError, match="should look like"):
        load_entry_point("no_colon")
    with pytest.raises(FileNotFoundError):
        load_entry_point(f"{tmp_path}/missing.py:predict")
    with pytest.raises(ValueError, match="not a callable"):
        load_entry_point(f"{f}:nothing")
