"""The embedded antipodal grasp sampler on synthetic boxes and cylinders, and object back-projection."""

import numpy as np
import pytest

from pipeline.core.geometry import is_rotation
from pipeline.core.types import Camera, Observation
from pipeline.grasp.base import GraspError, object_points
from pipeline.grasp.embedded import AntipodalConfig, AntipodalGrasp, estimate_normals
from pipeline.sim import make_world, observe
from pipeline.sim._execute import grasp_holds


def box_cloud(centre, size, step=0.003):
    """Points on all six faces of an axis-aligned box."""
    pts = []
    for ax in range(3):
        o = [a for a in range(3) if a != ax]
        g = np.meshgrid(*[np.arange(-size[a] / 2, size[a] / 2 + 1e-9, step) for a in o], indexing="ij")
        for s in (-1, 1):
            P = np.zeros((g[0].size, 3))
            P[:, o[0]], P[:, o[1]], P[:, ax] = g[0].ravel(), g[1].ravel(), s * size[ax] / 2
            pts.append(P)
    return np.concatenate(pts) + centre


def cylinder_cloud(centre, radius, height, n_theta=90, step=0.004):
    th, z = np.meshgrid(np.linspace(0, 2 * np.pi, n_theta, endpoint=False), np.arange(0, height, step))
    return np.stack([radius * np.cos(th).ravel(), radius * np.sin(th).ravel(), z.ravel()], 1) + centre


FAST = AntipodalConfig(samples=200, max_points=2500)


def test_box_grasp_closes_across_the_narrow_faces_from_above():
    centre = np.array([0.4, 0.0, 0.03])
    P = box_cloud(centre, (0.04, 0.07, 0.06))
    g = AntipodalGrasp(FAST).grasp(P, None, "green_block")
    assert g.backend == "embedded:antipodal-sampler" and g.object_name == "green_block"
    assert abs(g.width - 0.04) < 0.005
    # contacts on the opposite x faces
    assert sorted(np.round(g.contacts[:, 0] - centre[0], 3)) == [-0.02, 0.02]
    R = g.T_world_grasp[:3, :3]
    assert is_rotation(R)
    assert R[:, 2] @ np.array([0, 0, -1.0]) > 0.99  # approach straight down
    assert abs(R[:, 0] @ np.array([1.0, 0, 0])) > 0.99  # closing along x
    np.testing.assert_allclose(g.T_world_grasp[:3, 3], g.contacts.mean(axis=0))
    assert np.linalg.norm(g.T_world_grasp[:2, 3] - centre[:2]) < 0.01
    assert 0.0 < g.quality <= 1.0 and g.candidates > 10


def test_cylinder_grasp_width_is_the_diameter_and_is_deterministic():
    P = cylinder_cloud(np.array([0.3, 0.1, 0.0]), 0.03, 0.1)
    a = AntipodalGrasp(FAST).grasp(P, None, "bottle")
    b = AntipodalGrasp(FAST).grasp(P, None, "bottle")
    assert abs(a.width - 0.06) < 0.005
    np.testing.assert_array_equal(a.T_world_grasp, b.T_world_grasp)
    assert a.T_world_grasp[:3, 2] @ np.array([0, 0, -1.0]) > 0.99
    # the contacts face each other through the axis
    radial = a.contacts[:, :2] - [0.3, 0.1]
    assert radial[0] @ radial[1] < -0.0008


def test_a_hammer_seen_head_first_is_not_grasped_along_its_length():
    """Tabletop hammer, seed 6: the taller head is nearest the camera and the handle goes away from it.
    The symmetric completion mirrors the cloud about the head's top, which gives the head's front face a
    phantom partner 3.2 cm behind it, a pair that looks antipodal along the handle; the fingers would
    close on the whole 20 cm hammer there. The sampler must pick a grasp the hammer's real shape allows
    (the executor's own check, `grasp_holds`, says whether it does)."""
    w = make_world("hammer", 6)
    obs = observe(w)
    iid = next(i for i, n in obs.instance_names.items() if n == "hammer")
    P = object_points(obs, iid)
    g = AntipodalGrasp().grasp(P, None, "hammer")
    holds, width, why = grasp_holds(w, "hammer", g.T_world_grasp)
    assert holds, why
    assert abs(width - g.width) < 0.01, (width, g.width)  # the fingers meet the width the sampler reported
    unchecked = AntipodalGrasp(AntipodalConfig(span_slack=10.0)).grasp(P, None, "hammer")
    held, _, why_not = grasp_holds(w, "hammer", unchecked.T_world_grasp)
    assert not held and "across the fingers" in why_not  # what the check is there for


def test_too_wide_object_raises_with_a_reason():
    P = box_cloud(np.zeros(3), (0.12, 0.12, 0.12), step=0.01)
    with pytest.raises(GraspError, match="max_width"):
        AntipodalGrasp(FAST).grasp(P, None, "big_box")


def test_normals_point_outward():
    P = cylinder_cloud(np.zeros(3), 0.03, 0.1)
    N = estimate_normals(P)
    radial = P[:, :2] / np.linalg.norm(P[:, :2], axis=1, keepdims=True)
    assert np.median(np.sum(N[:, :2] * radial, axis=1)) > 0.95


def test_object_points_back_projects_the_mask():
    H, W = 40, 60
    K = np.array([[50.0, 0, 30], [0, 50.0, 20], [0, 0, 1]])
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    T_world_cam[2, 3] = 1.0
    depth = np.full((H, W), 0.9, np.float32)
    masks = np.zeros((H, W), np.int32)
    masks[15:25, 25:35] = 3
    depth[18, 28] = 0.0  # invalid pixel is skipped
    obs = Observation(
        rgb=np.zeros((H, W, 3), np.uint8), depth=depth, camera=Camera(K, T_world_cam, W, H),
        instruction="", instance_masks=masks, instance_names={3: "block"}, backend="test",
    )
    P = object_points(obs, 3)
    assert P.shape == (99, 3)
    np.testing.assert_allclose(P[:, 2], 0.1, atol=1e-6)  # table-top height in the world
    assert np.abs(P[:, 0]).max() < 0.1
