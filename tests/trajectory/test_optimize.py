"""Eq. 6: the solver reduces constraint cost, stays near xi0, records every iterate; both strategies agree."""

import threading
from dataclasses import replace

import numpy as np
import pytest

from emboalign_viz.bench.optimize import CountingEvaluator, bench_problem
from pipeline.core.config import OptimizeConfig
from pipeline.core.context import Cancelled, StageContext
from pipeline.core.geometry import make_pose, transform_points
from pipeline.core.types import Grasp, Trajectory
from pipeline.optimize import heuristic_trajectory, optimize

TARGET = np.array([0.45, 0.10, 0.08])
R_DOWN = np.diag([1.0, -1.0, -1.0])  # x closing, z approach pointing down


def _problem(T=10):
    """A block grasped at (0.3, 0, 0.03) carried in a line that ends 5 cm short of the target."""
    keypoints = np.array([[0.3, 0.0, 0.05], [0.3, 0.0, 0.01], [0.6, 0.3, 0.0]])
    grasped = np.array([True, True, False])
    start = np.array([0.3, 0.0, 0.03])
    end = TARGET - [0.0, 0.0, 0.02] - [0.05, 0.0, 0.0]  # keypoint 0 would end 5 cm from TARGET
    p = start + np.linspace(0, 1, T)[:, None] * (end - start)
    T_world_ee = make_pose(np.broadcast_to(R_DOWN, (T, 3, 3)), p)
    T_world_obj = T_world_ee @ np.linalg.inv(T_world_ee[0])
    xi0 = Trajectory(T_world_ee, T_world_obj, np.zeros(T), "retarget:0")

    def evaluator(ee, kp):
        goal = np.linalg.norm(kp[:, 0] - TARGET, axis=1) - 0.01
        floor = 0.02 - ee[:, 2]  # the gripper stays above 2 cm: satisfied along xi0
        return np.stack([goal, floor], axis=1)

    mask = np.zeros((T, 2), bool)
    mask[-1, 0] = True
    mask[:, 1] = True
    return xi0, keypoints, grasped, evaluator, mask, ("carry_to_target", "above_table")


def _final_keypoint(traj, xi0, keypoints):
    k_ee = transform_points(np.linalg.inv(xi0.T_world_ee[0]), keypoints[:1])
    return transform_points(traj.T_world_ee[-1], k_ee)[0]


def test_goal_constraint_met_and_rest_kept():
    xi0, kp, g, ev, mask, names = _problem()
    before = np.linalg.norm(_final_keypoint(xi0, xi0, kp) - TARGET)
    assert before == pytest.approx(0.05, abs=1e-9)
    traj, trace = optimize(xi0, kp, g, ev, mask, names, replace(OptimizeConfig(), lam=1e-3))
    after = np.linalg.norm(_final_keypoint(traj, xi0, kp) - TARGET)
    assert after < 0.0101
    assert trace.constraint_costs[-1, 0] < 1e-3 * trace.constraint_costs[0, 0]
    # frames with nothing violated stay exactly where the video put them
    np.testing.assert_allclose(traj.T_world_ee[:-1], xi0.T_world_ee[:-1], atol=1e-12)
    assert traj.source == "optimized"
    np.testing.assert_allclose(traj.T_world_obj[0], np.eye(4), atol=1e-12)


def test_larger_lambda_stays_closer_to_xi0():
    xi0, kp, g, ev, mask, names = _problem()
    fid, cost = [], []
    for lam in (1e-3, 1.0, 100.0):
        _, trace = optimize(xi0, kp, g, ev, mask, names, replace(OptimizeConfig(), lam=lam))
        fid.append(trace.fidelity[-1])
        cost.append(trace.constraint_costs[-1].sum())
    assert fid[0] > fid[1] > fid[2] > 0.0
    assert cost[0] < cost[1] < cost[2]


def test_every_iterate_is_recorded_from_xi0():
    xi0, kp, g, ev, mask, names = _problem(T=8)
    progress = []
    ctx = StageContext(on_progress=lambda f, t: progress.append(t))
    counted = CountingEvaluator(ev)
    traj, trace = optimize(xi0, kp, g, counted, mask, names, OptimizeConfig(), ctx)
    I = trace.iterates.shape[0]
    assert trace.iterates.shape == (I, 8, 6) and I >= 3
    assert trace.objective.shape == (I,) and trace.fidelity.shape == (I,)
    assert trace.constraint_costs.shape == (I, 2)
    np.testing.assert_allclose(trace.iterates[0, :, :3], xi0.T_world_ee[:, :3, 3])
    np.testing.assert_allclose(trace.iterates[0, :, 3:], 0.0)
    assert trace.objective[0] == pytest.approx((0.05 - 0.01) ** 2)
    assert trace.fidelity[0] == 0.0
    lam = OptimizeConfig().lam
    np.testing.assert_allclose(trace.objective, trace.constraint_costs.sum(1) + lam * trace.fidelity)
    np.testing.assert_allclose(trace.iterates[-1, :, :3], traj.T_world_ee[:, :3, 3], atol=1e-12)
    assert trace.objective[-1] < trace.objective[0]
    assert trace.success and trace.nit >= 1 and trace.constraint_names == names
    assert trace.params["method"] == "SLSQP-blockwise+batched-fd" and trace.params["lam"] == lam
    assert {"w_rot", "ftol", "maxiter"} <= set(trace.params)
    # fun and jac share one evaluator round trip per point
    assert counted.calls == trace.params["evaluator_calls"] <= trace.nfev + 2
    assert len(progress) >= trace.nit


def test_cancel_and_errors():
    xi0, kp, g, ev, mask, names = _problem()
    ctx = StageContext(cancel_event=threading.Event())
    ctx.cancel_event.set()
    with pytest.raises(Cancelled):
        optimize(xi0, kp, g, ev, mask, names, OptimizeConfig(), ctx)

    def broken(ee, k):
        v = ev(ee, k)
        v[:, 1] = np.nan
        return v

    _, trace = optimize(xi0, kp, g, broken, mask, names, OptimizeConfig())
    assert "above_table" in trace.message and "nan" in trace.message
    with pytest.raises(ValueError, match="mask"):
        optimize(xi0, kp, g, ev, mask[:3], names, OptimizeConfig())
    with pytest.raises(ValueError, match="names"):
        optimize(xi0, kp, g, ev, mask, names[:1], OptimizeConfig())
    with pytest.raises(ValueError, match="keypoints_xyz"):
        optimize(xi0, kp[:, :2], g, ev, mask, names, OptimizeConfig())


def test_heuristic_trajectory_lifts_and_holds():
    Tg = make_pose(R_DOWN, np.array([0.3, 0.0, 0.03]))
    grasp = Grasp(Tg, 0.04, 1.0, "block", np.zeros((2, 3)), 1, "test")
    traj = heuristic_trajectory(grasp, 9, lift=0.1)
    assert traj.source == "heuristic" and traj.T_world_ee.shape == (9, 4, 4)
    np.testing.assert_allclose(traj.T_world_ee[0], Tg)
    np.testing.assert_allclose(traj.T_world_ee[4:, 2, 3], 0.13)
    assert np.all(np.diff(traj.T_world_ee[:, 2, 3]) >= 0)
    np.testing.assert_allclose(traj.T_world_ee[:, :3, :3], np.broadcast_to(R_DOWN, (9, 3, 3)))


def test_blockwise_and_joint_solvers_agree():
    p = bench_problem(T=16, seed=1)
    args = (p["xi0"], p["keypoints"], p["grasped"], p["evaluator"], p["mask"], p["names"], OptimizeConfig())
    traj_b, tr_b = optimize(*args, solver="blockwise")
    traj_j, tr_j = optimize(*args, solver="joint")
    assert tr_j.params["method"] == "SLSQP-joint+batched-fd"
    assert tr_b.objective[-1] == pytest.approx(tr_j.objective[-1], rel=1e-3)
    np.testing.assert_allclose(traj_b.T_world_ee[:, :3, 3], traj_j.T_world_ee[:, :3, 3], atol=2e-4)
    assert tr_j.iterates.shape[0] == tr_j.nit + 1 or tr_j.iterates.shape[0] == tr_j.nit + 2
    with pytest.raises(ValueError, match="solver"):
        optimize(*args, solver="lbfgs")


def test_constraints_only_ablation_from_the_heuristic_start():
    xi0, kp, g, ev, mask, names = _problem()
    grasp = Grasp(xi0.T_world_ee[0], 0.04, 1.0, "block", np.zeros((2, 3)), 1, "test")
    start = heuristic_trajectory(grasp, 10)
    traj, _ = optimize(start, kp, g, ev, mask, names, replace(OptimizeConfig(), lam=1e-3))
    # a penalty, not a hard constraint: the residual excess is about lam * displacement
    assert np.linalg.norm(_final_keypoint(traj, start, kp) - TARGET) < 0.0105


def test_the_scene_moves_as_the_rollout_says():
    """With `scene_xyz`, a keypoint off the grasped object is where the rollout put it at each step (a block
    pushed ahead of the hammer), not where the observation had it: a goal relative to it follows it."""
    T = 10
    xi0, kp, g, _, mask, names = _problem(T)

    def evaluator(ee, k):  # keypoint 0 ends within 1 cm of keypoint 2, wherever keypoint 2 is
        goal = np.linalg.norm(k[:, 0] - k[:, 2], axis=1) - 0.01
        return np.stack([goal, 0.02 - ee[:, 2]], axis=1)

    scene = np.broadcast_to(kp, (T, 3, 3)).copy()
    scene[:, 2] = TARGET  # the rollout shows keypoint 2 at TARGET (the observation had it at (0.6, 0.3, 0))
    cfg = replace(OptimizeConfig(), lam=1e-3)
    moved, _ = optimize(xi0, kp, g, evaluator, mask, names, cfg, scene_xyz=scene)
    static, _ = optimize(xi0, kp, g, evaluator, mask, names, cfg)
    assert np.linalg.norm(_final_keypoint(moved, xi0, kp) - TARGET) < 0.0101
    # without it the goal aims at the observation's keypoint 2 (as low as the 2 cm floor lets it go)
    assert np.linalg.norm(_final_keypoint(static, xi0, kp)[:2] - kp[2, :2]) < 0.0101
    with pytest.raises(ValueError, match=r"scene_xyz should be \(T, K, 3\) = \(10, 3, 3\)"):
        optimize(xi0, kp, g, evaluator, mask, names, cfg, scene_xyz=scene[:5])
    bad = scene.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="should be finite"):
        optimize(xi0, kp, g, evaluator, mask, names, cfg, scene_xyz=bad)
