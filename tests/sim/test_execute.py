"""Kinematic execution: the clean scripted trajectory succeeds, a perturbed one fails."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.sim import TASKS, execute, make_world
from pipeline.sim import _geometry as geo
from pipeline.sim._execute import grasp_holds
from pipeline.sim._rollouts import simulate_truth


def oracle(task: str, seed: int = 0):
    """A retargeted trajectory from a clean rollout's true poses: xi_t = T_obj_t T_obj0^-1 T_grasp."""
    w = make_world(task, seed)
    priv = simulate_truth(w, 1, 40, seed)
    truth = priv.rollouts[0]
    assert truth.label == "clean"
    g = w.index(w.grasp_object)
    T_grasp = truth.T_world_ee[truth.params["t_grasp"]].copy()
    if task == "press":
        T_grasp[2, 3] -= 0.005  # the fingertips press into the arm's top
    ee = truth.poses[g] @ geo.inv_pose(truth.poses[g, 0]) @ T_grasp
    return w, ee, T_grasp


PERTURB = {"stack": 0.05, "place-securely": 0.05, "press": 0.05, "hammer": 0.08, "pour": 0.10, "open-lid": 0.05}


@pytest.mark.parametrize("task", TASKS)
def test_clean_succeeds_and_perturbed_fails(task):
    w, ee, T_grasp = oracle(task)
    v, rec = execute(w, ee, T_grasp, w.grasp_object)
    assert v.source == "kinematic-sim"
    assert v.success, v.reason
    assert rec["object_poses"].shape == (len(ee), len(w.objects), 4, 4)
    bad = ee.copy()
    d = np.array([0.0, 1.0, 0.0]) if task != "hammer" else np.cross([0, 0, 1.0], w.params["strike_dir"])
    if task == "open-lid":  # the lid is carried far anyway: miss the knob instead
        bad[:, :3, 3] += PERTURB[task] * d
    else:
        moving = np.abs(ee - ee[:1]).max(axis=(1, 2)) > 1e-9
        start = int(np.argmax(moving)) if task != "press" else 0
        bad[start:, :3, 3] += PERTURB[task] * d
    v2, _ = execute(w, bad, T_grasp, w.grasp_object)
    assert not v2.success, v2.reason
    assert v2.details["checks"] and v2.reason.startswith("failed")


def test_success_numbers_are_reported():
    w, ee, T_grasp = oracle("stack")
    v, _ = execute(w, ee, T_grasp, "green_block")
    assert v.details["xy_offset_m"] <= 0.02 and abs(v.details["height_gap_m"]) <= 0.01
    assert v.details["thresholds"]["max_xy_offset_m"] == 0.02


def test_grasp_width_and_reach():
    w = make_world("pour", 0)
    bowl = w.obj("bowl").pose
    T = geo.pose(np.diag([1.0, -1.0, -1.0]), bowl[:3, 3] + [0, 0, 0.04])
    holds, width, why = grasp_holds(w, "bowl", T)
    assert not holds and width > 0.085 and "across the fingers" in why
    w, ee, T_grasp = oracle("stack")
    far = ee.copy()
    far[:, 2, 3] += 0.1
    v, rec = execute(w, far, T_grasp, "green_block")
    assert not rec["grasp"]["attached"] and not v.success


def test_hammer_needs_the_hammer():
    w, ee, T_grasp = oracle("hammer")
    v, rec = execute(w, ee, T_grasp, "hammer")
    assert v.success and any(c["kind"] == "push" for c in rec["contacts"])
    assert v.details["block_displacement_m"] >= 0.03


def test_shapes_are_checked():
    w = make_world("stack", 0)
    with pytest.raises(ValueError, match=r"\(T, 4, 4\)"):
        execute(w, np.eye(4), np.eye(4), "green_block")
