"""Kabsch and per-frame retargeting: xi0_t = T_obj_t T_grasp."""

import numpy as np
import pytest

from pipeline.core.geometry import is_rotation, make_pose, rotvec_to_matrix, transform_points
from pipeline.core.types import DepthFit, Grasp, Track3D
from pipeline.retarget.rigid import kabsch, retarget


def _random_pose(rng, scale=1.0):
    return make_pose(rotvec_to_matrix(rng.normal(size=3) * scale), rng.normal(size=3) * 0.2)


def test_kabsch_exact_noise_free():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(10, 3)) * 0.05
    T_true = _random_pose(rng)
    T, rms = kabsch(P, transform_points(T_true, P))
    np.testing.assert_allclose(T, T_true, atol=1e-10)
    assert rms < 1e-12


def test_kabsch_handles_reflection_and_weights():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(6, 3))
    Q = P * np.array([1, 1, -1])  # a mirror image: best proper rotation, never det -1
    T, rms = kabsch(P, Q)
    assert is_rotation(T[:3, :3])
    assert rms > 0.1
    # a zero-weight outlier does not move the fit
    T_true = _random_pose(rng)
    Q = transform_points(T_true, P)
    Q[0] += 5.0
    w = np.ones(6)
    w[0] = 0.0
    T, rms = kabsch(P, Q, w)
    np.testing.assert_allclose(T, T_true, atol=1e-10)
    with pytest.raises(ValueError, match="Shapes of P and Q"):
        kabsch(P, Q[:3])


def _track(xyz, valid=None, rollout=3):
    T, K, _ = xyz.shape
    fit = DepthFit(1.0, 0.0, 0.0, 1.0, np.zeros((2, 2), np.float32), "depth")
    return Track3D(rollout, xyz, np.ones((T, K), bool) if valid is None else valid, fit, "test")


def _grasp():
    Tg = make_pose(np.diag([1.0, -1.0, -1.0]), np.array([0.4, 0.0, 0.03]))
    return Grasp(Tg, 0.04, 1.0, "block", np.zeros((2, 3)), 1, "test")


def _motion(T, rng):
    Ts = [np.eye(4)]
    for t in range(1, T):
        step = make_pose(rotvec_to_matrix(rng.normal(size=3) * 0.05), rng.normal(size=3) * 0.01)
        Ts.append(step @ Ts[-1])
    return np.stack(Ts)


def test_retarget_recovers_rigid_motion_exactly_and_under_noise():
    rng = np.random.default_rng(3)
    T = 12
    obj0 = np.array([0.4, 0.0, 0.03]) + rng.normal(size=(5, 3)) * 0.02
    other = np.array([[0.6, 0.2, 0.0], [0.6, 0.25, 0.0]])
    motion = _motion(T, rng)
    xyz = np.stack([np.concatenate([transform_points(M, obj0), other]) for M in motion])
    obj = np.array([True] * 5 + [False] * 2)
    traj = retarget(_track(xyz), obj, _grasp(), smooth_sigma=0)
    np.testing.assert_allclose(traj.T_world_obj, motion, atol=1e-9)
    np.testing.assert_allclose(traj.T_world_ee, motion @ _grasp().T_world_grasp, atol=1e-9)
    np.testing.assert_allclose(traj.T_world_obj[0], np.eye(4))
    assert traj.source == "retarget:3"
    assert traj.fit_residual.max() < 1e-9

    noisy = xyz + rng.normal(size=xyz.shape) * 0.001
    traj = retarget(_track(noisy), obj, _grasp(), smooth_sigma=0)
    # compare where the fit puts the object's points (a pose's translation alone mixes in the
    # rotation error times the distance to the world origin)
    moved = np.stack([transform_points(M, obj0) for M in traj.T_world_obj])
    err = np.linalg.norm(moved - xyz[:, :5], axis=-1)
    assert err.max() < 0.004
    assert 0.0003 < np.median(traj.fit_residual[1:]) < 0.003


def test_residual_grows_under_deformation():
    rng = np.random.default_rng(4)
    T = 10
    obj0 = np.array([0.4, 0.0, 0.03]) + rng.normal(size=(6, 3)) * 0.02
    stretch = np.linspace(1.0, 1.5, T)
    xyz = np.stack([(obj0 - obj0.mean(0)) * [s, 1, 1] + obj0.mean(0) for s in stretch])
    traj = retarget(_track(xyz), np.ones(6, bool), _grasp(), smooth_sigma=0)
    assert np.all(np.diff(traj.fit_residual) > 0)
    assert traj.fit_residual[-1] > 0.003


def test_too_few_valid_points_bridge_the_gap():
    rng = np.random.default_rng(5)
    T = 6
    obj0 = rng.normal(size=(4, 3)) * 0.03
    motion = _motion(T, rng)
    xyz = np.stack([transform_points(M, obj0) for M in motion])
    valid = np.ones((T, 4), bool)
    valid[3, :2] = False  # only 2 valid points at frame 3
    traj = retarget(_track(xyz, valid), np.ones(4, bool), _grasp(), smooth_sigma=0)
    # Frame 3 is interpolated between the fits of frames 2 and 4, and flagged.
    np.testing.assert_allclose(traj.T_world_obj[3][:3, 3], 0.5 * (motion[2][:3, 3] + motion[4][:3, 3]), atol=1e-9)
    assert np.isinf(traj.fit_residual[3])
    # A gap at the end holds the last fitted pose.
    valid_end = valid.copy()
    valid_end[3, :] = True
    valid_end[5, :2] = False
    traj_end = retarget(_track(xyz, valid_end), np.ones(4, bool), _grasp(), smooth_sigma=0)
    np.testing.assert_allclose(traj_end.T_world_obj[5], traj_end.T_world_obj[4])
    assert np.isfinite(traj.fit_residual[[0, 1, 2, 4, 5]]).all()
    np.testing.assert_allclose(traj.T_world_obj[4], motion[4], atol=1e-9)
    with pytest.raises(ValueError, match="object_kp"):
        retarget(_track(xyz, valid), np.ones(3, bool), _grasp(), smooth_sigma=0)


def test_smoothing_removes_rotation_jitter_from_noisy_few_points():
    rng = np.random.default_rng(11)
    T = 30
    obj0 = rng.normal(size=(5, 3)) * 0.015  # a small object: 1.5 cm spread
    # A smooth motion (as scripted object motion is): 2 deg and 5 mm per frame.
    motion = np.stack([make_pose(rotvec_to_matrix(np.array([0.0, 0.3, 1.0]) * np.radians(2.0) * t / 1.044),
                                 np.array([0.005, 0.002, 0.001]) * t) for t in range(T)])
    xyz = np.stack([transform_points(M, obj0) for M in motion]) + rng.normal(scale=0.002, size=(T, 5, 3))

    def rot_err(traj):
        d = [traj.T_world_obj[t][:3, :3] @ motion[t][:3, :3].T for t in range(T)]
        return np.degrees(np.mean([np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)) for R in d]))

    raw = retarget(_track(xyz), np.ones(5, bool), _grasp(), smooth_sigma=0)
    smooth = retarget(_track(xyz), np.ones(5, bool), _grasp())
    assert rot_err(smooth) < 0.7 * rot_err(raw)
    np.testing.assert_allclose(smooth.T_world_obj[0], np.eye(4))
