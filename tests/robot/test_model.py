"""Nova 2 model: FK against the published check poses, a DH cross-check, Jacobian, IK and IK paths."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pipeline.robot.frames import DEFAULT_TOOL_OFFSET_M, dobot_pose_to_T, tool_transform
from pipeline.robot.model import (
    JOINT_NAMES,
    MAX_FLANGE_DIST_M,
    Q_MAX,
    Q_MIN,
    QD_MAX,
    REACH_M,
    TCP_SPEED_MAX,
    IKConfig,
    Nova2Model,
    dh_fk_flange,
)


@pytest.fixture(scope="module")
def model() -> Nova2Model:
    return Nova2Model()


def down_pose(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """TCP at (x, y, z) pointing down (TCP z = world -z), rotated by yaw about the world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


def test_constants():
    assert JOINT_NAMES == ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
    np.testing.assert_allclose(np.rad2deg(Q_MAX), [360, 180, 156, 360, 360, 360])
    np.testing.assert_allclose(Q_MIN, -Q_MAX)
    np.testing.assert_allclose(QD_MAX, 2.356194490192345)
    assert TCP_SPEED_MAX == 1.6 and REACH_M == 0.625
    assert MAX_FLANGE_DIST_M == pytest.approx(0.6673, abs=1e-4)


@pytest.mark.parametrize(
    "q_deg, pose",
    [
        ([0, 0, 0, 0, 0, 0], [0.0, -205.5, 848.4, -90, 0, 180]),
        ([0, 0, -90, 0, 90, 0], [345.0, -117.5, 415.4, 180, 0, -90]),
        ([0, -90, 0, 0, 0, 0], [625.0, -205.5, 223.4, 90, -90, 0]),
    ],
)
def test_fk_reproduces_published_check_poses(model, q_deg, pose):
    T = model.fk_flange(np.deg2rad(q_deg))
    T_ref = dobot_pose_to_T(pose)
    # The notes round to 0.1 mm (a3 = 225.01 mm gives 345.01 and 625.01).
    np.testing.assert_allclose(T[:3, 3], T_ref[:3, 3], atol=1.1e-4)
    np.testing.assert_allclose(T[:3, :3], T_ref[:3, :3], atol=1e-9)


def test_dh_table_cross_checks_urdf_on_200_random_configurations(model):
    rng = np.random.default_rng(7)
    pos_err = rot_err = 0.0
    for q in rng.uniform(Q_MIN, Q_MAX, size=(200, 6)):
        A, B = model.fk_flange(q), dh_fk_flange(q)
        pos_err = max(pos_err, float(np.linalg.norm(A[:3, 3] - B[:3, 3])))
        rot_err = max(rot_err, float(np.abs(A[:3, :3] - B[:3, :3]).max()))
    assert pos_err <= 1e-5
    assert rot_err <= 1e-5


def test_tool_transform_is_applied(model):
    q = np.deg2rad([10, -20, 30, -40, 50, -60])
    T_f, T_t = model.fk_flange(q), model.fk(q)
    np.testing.assert_allclose(T_t, T_f @ tool_transform(), atol=1e-12)
    np.testing.assert_allclose(T_t[:3, 3] - T_f[:3, 3], DEFAULT_TOOL_OFFSET_M * T_f[:3, 2], atol=1e-12)
    # q = 0: the flange faces -y, so the TCP is 0.166 m further along -y.
    np.testing.assert_allclose(model.fk(np.zeros(6))[:3, 3], [0.0, -0.205504 - 0.166, 0.2234 + 0.28 + 0.22501 + 0.12], atol=1e-9)
    short = Nova2Model(tool_transform(0.05))
    assert np.linalg.norm(short.fk(q)[:3, 3] - T_f[:3, 3]) == pytest.approx(0.05, abs=1e-12)


def test_link_poses_for_drawing(model):
    q = np.deg2rad([0, 0, -90, 0, 90, 0])
    poses = model.link_poses(q)
    assert list(poses) == ["base_link", "Link1", "Link2", "Link3", "Link4", "Link5", "Link6", "tcp"]
    np.testing.assert_allclose(poses["base_link"], np.eye(4))
    np.testing.assert_allclose(poses["Link1"][:3, 3], [0, 0, 0.2234])
    np.testing.assert_allclose(poses["Link3"][:3, 3], [0, 0, 0.5034], atol=1e-12)
    np.testing.assert_allclose(poses["Link6"], model.fk_flange(q))
    np.testing.assert_allclose(poses["tcp"], model.fk(q))


def test_jacobian_matches_finite_differences(model):
    q = np.array([0.3, -0.5, -1.2, 0.4, 1.1, -0.7])
    J = model.jacobian(q)
    T0, eps = model.fk(q), 1e-7
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        T1 = model.fk(q + dq)
        np.testing.assert_allclose((T1[:3, 3] - T0[:3, 3]) / eps, J[:3, j], atol=1e-5)
        W = (T1[:3, :3] @ T0[:3, :3].T - np.eye(3)) / eps
        np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], J[3:, j], atol=1e-5)


def test_ik_round_trip_on_random_reachable_poses(model):
    rng = np.random.default_rng(3)
    for _ in range(40):
        q_true = rng.uniform(Q_MIN, Q_MAX)
        q_true[2] = rng.uniform(0.3, 2.5) * rng.choice([-1, 1])  # away from the stretched elbow
        T = model.fk(q_true)
        r = model.ik(T, q_true + rng.uniform(-0.25, 0.25, 6))
        assert r.reachable, r.reason
        assert r.reason == ""
        assert r.pos_err_m < 1e-6 and r.rot_err_rad < 1e-6
        np.testing.assert_allclose(model.fk(r.q), T, atol=1e-6)
        assert np.all(r.q >= Q_MIN) and np.all(r.q <= Q_MAX)


def test_ik_tabletop_grasp_from_home(model):
    home = np.array([0.0, 0.4684, -1.3719, 0.0, 1.7695, 0.0])
    T = down_pose(0.45, 0.0, 0.05)
    r = model.ik(T, home)
    assert r.reachable
    np.testing.assert_allclose(model.fk(r.q)[:3, 3], [0.45, 0.0, 0.05], atol=1e-6)
    np.testing.assert_allclose(model.fk(r.q)[:3, 2], [0, 0, -1], atol=1e-6)


def test_unreachable_target_is_reported_not_raised(model):
    T = down_pose(0.9, 0.0, 0.3)
    r = model.ik(T, np.zeros(6))
    assert not r.reachable
    p_flange = (T @ np.linalg.inv(tool_transform()))[:3, 3]
    dist = np.linalg.norm(p_flange - [0, 0, 0.2234])
    assert f"{dist:.3f} m from the shoulder" in r.reason
    assert "reach is 0.625 m" in r.reason
    assert r.pos_err_m > 0.1
    assert np.all(r.q >= Q_MIN) and np.all(r.q <= Q_MAX)


def test_ik_tolerances_come_from_config(model):
    q = np.array([0.2, -0.4, -1.5, 0.3, 1.4, 0.1])
    loose = IKConfig(max_iters=1, pos_tol_m=1.0, rot_tol_rad=3.2, restarts=0)
    tight = IKConfig(max_iters=1, restarts=0)
    T = model.fk(q + 0.2)
    assert model.ik(T, q, loose).reachable
    r = model.ik(T, q, tight)
    assert not r.reachable and r.iterations == 1 and "did not converge" in r.reason


def test_ik_path_is_continuous_and_seeded(model):
    home = np.array([0.0, 0.4684, -1.3719, 0.0, 1.7695, 0.0])
    s = np.linspace(0, 1, 48)
    T_seq = np.stack([down_pose(0.30 + 0.15 * a, -0.15 + 0.3 * a, 0.05 + 0.2 * np.sin(np.pi * a), 0.5 * a) for a in s])
    q0 = model.ik(T_seq[0], home).q
    t0 = time.perf_counter()
    path = model.ik_path(T_seq, q0)
    elapsed = time.perf_counter() - t0
    print(f"ik_path over 48 waypoints: {elapsed * 1000:.1f} ms")
    assert path.first_failure is None
    assert path.q.shape == (48, 6) and path.reasons == [""] * 48
    assert path.pos_err_m.max() < 1e-6 and path.rot_err_rad.max() < 1e-5
    assert np.abs(np.diff(path.q, axis=0)).max() < 0.1
    assert np.abs(path.q[0] - q0).max() < 1e-6


def test_ik_path_flags_a_branch_flip(model):
    # Spinning the TCP 0.6 rad about its own axis between two waypoints forces joint6 to jump 0.6 rad.
    home = np.array([0.0, 0.4684, -1.3719, 0.0, 1.7695, 0.0])
    T_seq = np.stack([down_pose(0.40, 0.0, 0.10, yaw) for yaw in (0.0, 0.05, 0.10, 0.70, 0.75)])
    q0 = model.ik(T_seq[0], home).q
    path = model.ik_path(T_seq, q0, IKConfig(max_joint_step_rad=0.35))
    np.testing.assert_array_equal(path.reachable, [True, True, True, False, True])
    assert path.first_failure == 3
    assert "branch flip: joint6 jumps 0.600 rad from waypoint 2 (limit 0.350 rad)" == path.reasons[3]
    # The solve itself is exact: only the jump makes it unusable.
    assert path.pos_err_m[3] < 1e-6


def test_ik_path_reports_first_unreachable_waypoint(model):
    home = np.array([0.0, 0.4684, -1.3719, 0.0, 1.7695, 0.0])
    xs = np.linspace(0.40, 0.90, 11)
    T_seq = np.stack([down_pose(x, 0.0, 0.25) for x in xs])
    path = model.ik_path(T_seq, model.ik(T_seq[0], home).q)
    i = path.first_failure
    assert i is not None and 0.5 < xs[i] <= 0.65
    assert not path.reachable[i:].any() and path.reachable[:i].all()
    assert path.reasons[-1].startswith("the flange target is")
