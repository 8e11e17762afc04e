"""Trial planning and pre-flight: program layout, speed limits at every sample, and each refusal."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.robot.model import QD_MAX, Nova2Model
from pipeline.robot.plan import Plan, PlanConfig, build_program, densify, plan, preflight

HOME = np.array([0.0, 0.4684, -1.3719, 0.0, 1.7695, 0.0])


def down_pose(x: float, y: float, z: float) -> np.ndarray:
    """TCP at (x, y, z) pointing down: TCP z = world -z, TCP x = world x."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


@pytest.fixture(scope="module")
def model() -> Nova2Model:
    return Nova2Model()


@pytest.fixture(scope="module")
def grasp() -> np.ndarray:
    return down_pose(0.45, 0.0, 0.05)


@pytest.fixture(scope="module")
def traj() -> np.ndarray:
    """Lift the object 0.15 m while sliding 0.1 m in y and 0.05 m back in x (30 poses)."""
    s = np.linspace(0, 1, 30)
    return np.stack([down_pose(0.45 - 0.05 * a, 0.10 * a, 0.05 + 0.15 * a) for a in s])


@pytest.fixture(scope="module")
def base_plan(model, grasp, traj) -> Plan:
    return plan(build_program(grasp, traj), model, HOME)


def object_cloud(centre, half=0.02, n=6) -> np.ndarray:
    """Points on a small cube (the grasped object) around `centre`."""
    g = np.linspace(-half, half, n)
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + np.asarray(centre)


def table_cloud(z=0.0) -> np.ndarray:
    g = np.linspace(-0.6, 0.6, 61)
    x, y = np.meshgrid(g, g, indexing="ij")
    P = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)
    return P[np.hypot(P[:, 0], P[:, 1]) > 0.12]  # no table under the robot's own base


def hand_made(base: Plan, q: np.ndarray, model: Nova2Model, period=0.03) -> Plan:
    """A Plan with the given joints at the servo period (for refusals the planner never produces)."""
    K = len(q)
    return dataclasses.replace(base, t=np.arange(K) * period, q=q, T_world_tcp=model.fk_batch(q),
                               segment=np.zeros(K, dtype=int))


def test_build_program_segments_and_heights(grasp, traj):
    prog = build_program(grasp, traj)
    assert [s.name for s in prog] == ["approach", "descend", "close", "follow", "open", "retreat"]
    assert [s.kind for s in prog] == ["joint", "cartesian", "gripper", "cartesian", "gripper", "cartesian"]
    assert [s.gripper for s in prog] == [None, None, 1, None, 0, None]
    pre = prog[0].T_world_tcp[0]
    np.testing.assert_allclose(pre[:3, 3], [0.45, 0.0, 0.15])  # 0.10 m back along -approach = up
    np.testing.assert_allclose(pre[:3, :3], grasp[:3, :3])
    np.testing.assert_allclose(prog[1].T_world_tcp, np.stack([pre, grasp]))
    assert prog[3].T_world_tcp.shape == (30, 4, 4)
    np.testing.assert_allclose(prog[5].T_world_tcp[1][:3, 3], [0.40, 0.10, 0.30])
    custom = build_program(grasp, traj, PlanConfig(approach_height_m=0.05, retreat_height_m=0.2))
    assert custom[0].T_world_tcp[0][2, 3] == pytest.approx(0.10)
    assert custom[5].T_world_tcp[1][2, 3] == pytest.approx(0.40)


def test_build_program_checks_shapes(grasp):
    with pytest.raises(ValueError, match=r"T_world_ee_traj should have shape \(T, 4, 4\)"):
        build_program(grasp, np.eye(4))


def test_densify_steps_are_at_most_5_mm():
    P = densify(np.stack([down_pose(0.4, 0, 0.1), down_pose(0.4, 0, 0.2)]), 0.005, 0.05)
    assert len(P) == 21
    np.testing.assert_allclose(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1), 0.005)


def test_plan_respects_joint_and_tcp_speed_at_every_sample(base_plan, grasp, traj, model):
    cfg = PlanConfig()
    p = base_plan
    assert p.ik.first_failure is None
    np.testing.assert_allclose(np.diff(p.t), cfg.servo_period_s, atol=1e-12)
    dt = np.diff(p.t)[:, None]
    qd = np.abs(np.diff(p.q, axis=0)) / dt
    assert np.all(qd <= cfg.joint_speed_frac * QD_MAX * (1 + 1e-9))
    v = np.linalg.norm(np.diff(p.T_world_tcp[:, :3, 3], axis=0), axis=1) / dt[:, 0]
    assert v.max() <= cfg.tcp_speed_max_m_s * (1 + 1e-9)
    assert v.max() > 0.9 * cfg.tcp_speed_max_m_s  # the limit binds somewhere: not needlessly slow
    np.testing.assert_allclose(p.q[0], HOME)
    np.testing.assert_allclose(p.T_world_tcp[-1][:3, 3], [0.40, 0.10, 0.30], atol=1e-3)
    assert list(np.unique(p.segment)) == [0, 1, 2, 3, 4, 5]
    assert np.all(np.diff(p.segment) >= 0)


def test_plan_gripper_events_hold_still_at_the_grasp(base_plan, grasp, traj):
    p, cfg = base_plan, PlanConfig()
    (k_close, v_close), (k_open, v_open) = p.gripper_events
    assert (v_close, v_open) == (1, 0)
    np.testing.assert_allclose(p.T_world_tcp[k_close][:3, 3], grasp[:3, 3], atol=1e-3)
    np.testing.assert_allclose(p.T_world_tcp[k_open][:3, 3], traj[-1][:3, 3], atol=1e-3)
    n_hold = int(cfg.gripper_dwell_s / cfg.servo_period_s)
    for k in (k_close, k_open):
        np.testing.assert_allclose(p.q[k:k + n_hold], np.repeat(p.q[k][None], n_hold, 0), atol=1e-12)
    assert p.segment_names[p.segment[k_close + 1]] == "close"


def test_plan_with_a_moved_base(model, grasp, traj, base_plan):
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = (0.1, -0.2, 0.0)
    p = plan(build_program(T_world_base @ grasp, T_world_base @ traj), model, HOME, T_world_base=T_world_base)
    np.testing.assert_allclose(p.q, base_plan.q, atol=1e-6)
    np.testing.assert_allclose(p.T_world_tcp[:, :3, 3], base_plan.T_world_tcp[:, :3, 3] + [0.1, -0.2, 0.0], atol=1e-6)


def test_clean_plan_passes_preflight(base_plan, model, grasp):
    obj = object_cloud(grasp[:3, 3] + [0, 0, -0.01])
    cloud = np.concatenate([obj, table_cloud(-0.005)])
    mask = np.arange(len(cloud)) < len(obj)
    pf = preflight(base_plan, model, PlanConfig(), HOME, cloud, mask, calibrated=True)
    assert pf.ok, [c.detail for c in pf.failures]
    names = [c.name for c in pf.checks]
    assert names == ["ik", "joint-limits", "workspace", "joint-speed", "tcp-speed", "joint-acceleration", "timing",
                     "table", "collision", "jumps", "start", "calibration"]
    assert "216 grasped-object points exempt" in pf.by_name("collision").detail


def test_unreachable_grasp_fails_ik_check(model):
    far = down_pose(0.90, 0.0, 0.05)
    p = plan(build_program(far, far[None]), model, HOME)
    c = preflight(p, model, PlanConfig(), HOME, calibrated=True).by_name("ik")
    assert not c.ok and c.waypoint == 0
    assert "segment 'approach'" in c.detail and "m from the shoulder; reach is 0.625 m" in c.detail


def test_waypoint_outside_workspace_is_refused(base_plan, model):
    cfg = PlanConfig(workspace_max_m=(0.42, 0.7, 0.9))
    c = preflight(base_plan, model, cfg, HOME, calibrated=True).by_name("workspace")
    assert not c.ok
    k = c.waypoint
    x = base_plan.T_world_tcp[:, 0, 3]
    assert x[k] > 0.42 and np.all(x[:k] <= 0.42 + 1e-9)  # the TCP is the first point to leave
    assert f"sample {k} " in c.detail and "tcp at (" in c.detail and "x [-0.70, 0.42]" in c.detail


def test_grasp_below_the_table_is_refused(model, traj):
    low = down_pose(0.45, 0.0, 0.004)
    p = plan(build_program(low, traj), model, HOME)
    c = preflight(p, model, PlanConfig(), HOME, calibrated=True).by_name("table")
    assert not c.ok
    z = p.T_world_tcp[:, 2, 3]
    assert z[c.waypoint] < 0.01 and np.all(z[:c.waypoint] >= 0.01)
    assert f"tcp at z = {z[c.waypoint]:.3f} m is below the table plus margin, z = 0.010 m" in c.detail
    assert p.segment_names[p.segment[c.waypoint]] in ("descend", "close")  # the dwell holds the lowest pose


def test_joint_speed_refused_on_a_hand_made_plan(base_plan, model):
    q = np.repeat(HOME[None], 10, 0)
    q[:, 0] += 0.05 * np.arange(10)  # 0.05 rad per 0.03 s = 1.667 rad/s > 0.5 * 2.356
    pf = preflight(hand_made(base_plan, q, model), model, PlanConfig(), HOME, calibrated=True)
    c = pf.by_name("joint-speed")
    assert not c.ok and c.waypoint == 0
    assert "joint1 moves at 1.667 rad/s, limit 1.178 rad/s (9 steps too fast)" in c.detail
    assert pf.by_name("jumps").ok  # 0.05 rad fits one servo period at full hardware speed


def test_tcp_speed_refused_on_a_hand_made_plan(base_plan, model):
    q = np.repeat(HOME[None], 6, 0)
    q[:, 1] += 0.03 * np.arange(6)  # joint2 at 1 rad/s swings the TCP faster than 0.25 m/s
    c = preflight(hand_made(base_plan, q, model), model, PlanConfig(), HOME, calibrated=True).by_name("tcp-speed")
    v = np.linalg.norm(np.diff(model.fk_batch(q)[:, :3, 3], axis=0), axis=1) / 0.03
    assert v.min() > 0.25
    assert not c.ok and f"the TCP moves at {v[0]:.3f} m/s, limit 0.250 m/s (5 steps too fast)" in c.detail


def test_jump_between_samples_is_refused(base_plan, model):
    q = np.repeat(HOME[None], 5, 0)
    q[3:, 4] += 0.2
    c = preflight(hand_made(base_plan, q, model), model, PlanConfig(), HOME, calibrated=True).by_name("jumps")
    assert not c.ok and c.waypoint == 2
    assert "joint5 jumps 0.200 rad, more than the 0.0707 rad the arm can move in one 0.030 s servo period" in c.detail


def test_start_far_from_current_joints_is_refused(base_plan, model):
    q_now = HOME + np.array([0.2, 0, 0, 0, 0, 0])
    c = preflight(base_plan, model, PlanConfig(), q_now, calibrated=True).by_name("start")
    assert not c.ok and c.waypoint == 0
    assert "joint1 is 0.200 rad from the robot's current 0.200 rad (tolerance 0.050 rad)" in c.detail


def test_point_blob_on_the_path_is_a_collision(base_plan, model):
    blob = object_cloud([0.45, 0.0, 0.25], half=0.01, n=3)  # above the pre-grasp: the gripper descends through it
    c = preflight(base_plan, model, PlanConfig(), HOME, blob, calibrated=True).by_name("collision")
    assert not c.ok
    assert base_plan.segment_names[base_plan.segment[c.waypoint]] in ("approach", "descend")
    assert "from a cloud point at (0.4" in c.detail and "clearance is 0.010 m" in c.detail


def test_grasped_points_are_exempt_and_others_are_not(base_plan, model, grasp):
    obj = object_cloud(grasp[:3, 3] + [0, 0, -0.01])
    cfg = PlanConfig()
    exempt = preflight(base_plan, model, cfg, HOME, obj, np.ones(len(obj), bool), calibrated=True)
    assert exempt.by_name("collision").ok
    hit = preflight(base_plan, model, cfg, HOME, obj, np.zeros(len(obj), bool), calibrated=True).by_name("collision")
    assert not hit.ok and ": gripper is " in hit.detail


def test_uncalibrated_session_is_refused(base_plan, model):
    pf = preflight(base_plan, model, PlanConfig(), HOME, calibrated=False)
    assert not pf.ok
    assert [c.name for c in pf.failures] == ["calibration"]
    assert "cannot be dispatched" in pf.by_name("calibration").detail
