"""SE(3) helpers: rotation vectors, quaternion orders (viser wxyz, scipy xyzw), poses."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.core import geometry as geo


def test_rotvec_matrix_round_trip_and_scipy_agreement():
    rng = np.random.default_rng(0)
    rv = rng.normal(size=(20, 3))
    rv *= (rng.uniform(0, np.pi - 1e-3, 20) / np.linalg.norm(rv, axis=1))[:, None]
    R = geo.rotvec_to_matrix(rv)
    np.testing.assert_allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(geo.matrix_to_rotvec(R), rv, atol=1e-9)
    assert geo.is_rotation(R)


def test_rotvec_near_zero_is_smooth():
    tiny = np.array([1e-10, -2e-10, 3e-10])
    np.testing.assert_allclose(geo.rotvec_to_matrix(tiny), np.eye(3) + geo.skew(tiny), atol=1e-15)
    assert geo.rotvec_to_matrix(np.zeros(3)).shape == (3, 3)


def test_quaternion_orders():
    R = Rotation.from_rotvec([0.3, -0.2, 0.9])
    q_xyzw = R.as_quat()
    q_wxyz = geo.matrix_to_quat_wxyz(R.as_matrix())
    assert q_wxyz[0] == pytest.approx(abs(q_xyzw[3]))
    np.testing.assert_allclose(geo.quat_wxyz_to_xyzw(q_wxyz), q_xyzw * np.sign(q_xyzw[3]))
    np.testing.assert_allclose(geo.quat_wxyz_to_matrix(q_wxyz), R.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(geo.quat_xyzw_to_matrix(q_xyzw), R.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(geo.quat_xyzw_to_wxyz(geo.quat_wxyz_to_xyzw(q_wxyz)), q_wxyz)
    # identity: viser's wxyz is (1, 0, 0, 0)
    np.testing.assert_allclose(geo.matrix_to_quat_wxyz(np.eye(3)), [1, 0, 0, 0])


def test_pose_inverse_and_transform():
    T = geo.make_pose(geo.rotvec_to_matrix(np.array([0.1, 0.7, -0.4])), np.array([0.3, -0.1, 0.5]))
    np.testing.assert_allclose(T @ geo.invert_pose(T), np.eye(4), atol=1e-12)
    P = np.array([[0.0, 0, 0], [1, 2, 3]])
    np.testing.assert_allclose(geo.transform_points(T, P)[0], T[:3, 3])
    pos, q = geo.pose_to_xyz_wxyz(T)
    np.testing.assert_allclose(geo.quat_wxyz_to_matrix(q), T[:3, :3], atol=1e-12)


def test_shape_errors_have_messages():
    with pytest.raises(ValueError, match="rotvec"):
        geo.rotvec_to_matrix(np.zeros(4))
    with pytest.raises(ValueError, match="q_wxyz"):
        geo.quat_wxyz_to_xyzw(np.zeros(3))
