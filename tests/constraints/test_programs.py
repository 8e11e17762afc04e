"""Parsing, batched evaluation against the per-row loop, Eq. 2, ReKep folders and `check`."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from emboalign_viz.bench.rescore import BENCH_METADATA, BENCH_PROGRAM, _loop_values, _rollouts, _source
from pipeline.constraints import (
    check_program,
    export_rekep,
    import_rekep,
    parse_program,
    scope_mask,
    spatial_cost,
)

HELPERS = '''
def midpoint(a, b):
    """Helper: the midpoint."""
    return (a + b) / 2

def dist(a, b):
    return np.linalg.norm(a - b)

def dist_to_mid(p, a, b):
    return dist(p, midpoint(a, b))

def fact(n):
    if n <= 1:
        return 1
    return n * fact(n - 1)

def goal_mid(end_effector, keypoints):
    """The gripper is between keypoints 2 and 3."""
    return dist_to_mid(end_effector, keypoints[2], keypoints[3]) - 0.01 * fact(3)
'''

CONTROL_FLOW = '''
def clamp_pos(x):
    return x if x > 0 else 0.0

def path_branches(end_effector, keypoints):
    """Nested ifs with early returns."""
    h = keypoints[1][2] - keypoints[4][2]
    if h < 0:
        if keypoints[1][0] > 0:
            return -h
        else:
            h = h * 2
    elif h > 0.3:
        return h - 0.3
    return h - 0.1

def goal_logic(end_effector, keypoints):
    """and/or/not, chained comparisons, loops, item and augmented assignment."""
    total = 0.0
    v = np.zeros(3)
    for i in range(3):
        v[i] = keypoints[i][i]
        total += abs(v[i])
    inside = -0.2 < keypoints[0][0] < 0.2 and not keypoints[0][1] > 0.3
    bonus = 1.0 if inside or total > 1.0 else -1.0
    return clamp_pos(total - 0.5) + bonus + max(v) - min(v[0], v[1]) + sum([v[0], v[2]])

def goal_point_list(end_effector, keypoints):
    pts = [keypoints[i] for i in range(3, 6)]
    c = np.mean(np.array(pts), axis=0)
    d = np.dot(c - end_effector, np.array([0.0, 0.0, 1.0]))
    if d > 0:
        d = d * d
    return float(d) + np.linalg.norm(np.cross(keypoints[1] - keypoints[0], [0, 0, 1]))
'''


def _assert_matches_loop(sandbox, source, ee, kp, grasped, metadata=None):
    program = parse_program(source, metadata=metadata)
    assert program.program_error is None and all(c.error is None for c in program.constraints)
    res = sandbox.evaluate(program, ee, kp, grasped)
    assert res.errors == {}
    ref = _loop_values(source, ee[:, None], kp[:, None], grasped, program.names)[:, 0]
    np.testing.assert_allclose(res.values, ref, rtol=1e-12, atol=1e-12)
    return program, res


def test_parse_scopes_stages_docs():
    p = parse_program(BENCH_PROGRAM.replace("OFFSET", "0.02"), metadata=BENCH_METADATA)
    assert p.program_error is None
    assert p.names[:2] == ("stage1_subgoal_constraint1", "stage1_path_constraint1")
    specs = {c.name: c for c in p.constraints}
    assert (specs["stage1_subgoal_constraint1"].scope, specs["stage1_subgoal_constraint1"].stage) == ("goal", 1)
    assert (specs["stage2_path_constraint2"].scope, specs["stage2_path_constraint2"].stage) == ("path", 2)
    assert specs["stage2_subgoal_constraint2"].doc == "The pen points down."
    assert p.num_stages == 2 and p.stage_bounds == (0.0, 0.5, 1.0)
    assert p.grasp_keypoints == (1, -1) and p.grasp_keypoint == 1 and p.release_keypoints == (-1, 1)
    q = parse_program("def path_keep(end_effector, keypoints):\n    return 0.0\n\ndef far(end_effector, keypoints):\n    return 1.0\n")
    assert [(c.name, c.scope, c.stage) for c in q.constraints] == [("path_keep", "path", 1), ("far", "goal", 1)]
    assert q.num_stages == 1 and q.stage_bounds == (0.0, 1.0) and q.grasp_keypoint is None


def test_parse_reads_rekep_constants_and_never_raises():
    src = "num_stages = 2\ngrasp_keypoints = [3, -1]\nrelease_keypoints = [-1, 3]\n" + (
        "def stage2_subgoal_constraint1(end_effector, keypoints):\n    return 0.0\n"
    )
    p = parse_program(src)
    assert p.num_stages == 2 and p.grasp_keypoint == 3
    for bad in ["", "def (", "x = 1", 42, "def f(a):\n    return a\n"]:
        q = parse_program(bad)  # type: ignore[arg-type]
        assert q.program_error


def test_helpers_call_each_other(sandbox, scene):
    ee, kp, grasped = scene
    program, res = _assert_matches_loop(sandbox, HELPERS, ee, kp, grasped)
    assert program.names == ("goal_mid",) and res.vectorized
    expected = np.linalg.norm(ee - (kp[:, 2] + kp[:, 3]) / 2, axis=1) - 0.06
    np.testing.assert_allclose(res.values[:, 0], expected, rtol=1e-12)


def test_control_flow_is_vectorized_and_equal_to_the_loop(sandbox, scene):
    ee, kp, grasped = scene
    _, res = _assert_matches_loop(sandbox, CONTROL_FLOW, ee, kp, grasped)
    assert res.per_constraint_vectorized == {"path_branches": True, "goal_logic": True, "goal_point_list": True}


def test_rekep_style_program_is_vectorized_and_exact(sandbox):
    ee, kp = _rollouts(4, 12, 12)
    grasped = np.zeros(12, bool)
    grasped[[0, 1]] = True
    program, res = _assert_matches_loop(sandbox, _source(0), ee.reshape(-1, 3), kp.reshape(-1, 12, 3), grasped, BENCH_METADATA)
    assert res.vectorized
    ref = _loop_values(_source(0), ee, kp, grasped, program.names).reshape(-1, 6)
    np.testing.assert_array_equal(res.values, ref)


def test_unbatchable_function_falls_back_to_the_loop(sandbox, scene):
    ee, kp, grasped = scene
    src = (
        "def goal_while(end_effector, keypoints):\n"
        "    x = keypoints[0][0]\n    n = 0\n"
        "    while x < 1.0 and n < 50:\n        x = x + 0.1\n        n += 1\n"
        "    return float(n)\n"
    )
    _, res = _assert_matches_loop(sandbox, src, ee, kp, grasped)
    assert res.vectorized is False and res.per_constraint_vectorized == {"goal_while": False}


def test_error_messages_are_per_constraint(sandbox, scene):
    ee, kp, grasped = scene
    src = (
        "def goal_ok(end_effector, keypoints):\n    return get_grasping_cost_by_keypoint_idx(1) - 1.0\n\n"
        "def goal_vec(end_effector, keypoints):\n    return keypoints[3]\n\n"
        "def goal_nan(end_effector, keypoints):\n    return np.sqrt(keypoints[0][0])\n"
    )
    res = sandbox.evaluate(parse_program(src), ee, kp, grasped)
    np.testing.assert_array_equal(res.values[:, 0], -1.0)
    assert res.errors["goal_vec"].startswith("goal_vec: returned ndarray of shape (3,), expected a float")
    neg = int((kp[:, 0, 0] < 0).sum())
    assert f"goal_nan: returned NaN (in {neg} of 40 rows" in res.errors["goal_nan"]
    assert np.isnan(res.values[kp[:, 0, 0] < 0, 2]).all() and np.isfinite(res.values[kp[:, 0, 0] >= 0, 2]).all()


def test_evaluator_callable(sandbox, scene):
    ee, kp, grasped = scene
    program = parse_program(HELPERS)
    fn = sandbox.evaluator(program, grasped)
    assert fn(ee, kp).shape == (40, 1) and fn.last.errors == {}


def _program_for_scopes():
    src = "\n".join(
        f"def {n}(end_effector, keypoints):\n    return 0.0\n"
        for n in ["stage1_subgoal_constraint1", "stage1_path_constraint1", "stage2_subgoal_constraint1", "stage2_path_constraint1"]
    )
    return parse_program(src, metadata={"num_stages": 2, "stage_bounds": [0.0, 0.25, 1.0]})


def test_scope_mask():
    p = _program_for_scopes()
    m = scope_mask(p, 8)
    assert m.shape == (8, 4)
    np.testing.assert_array_equal(np.flatnonzero(m[:, 0]), [1])
    np.testing.assert_array_equal(np.flatnonzero(m[:, 1]), [0, 1])
    np.testing.assert_array_equal(np.flatnonzero(m[:, 2]), [7])
    np.testing.assert_array_equal(np.flatnonzero(m[:, 3]), [2, 3, 4, 5, 6, 7])
    assert scope_mask(p, 8, mode="uniform").all()
    off = replace(p, constraints=(replace(p.constraints[0], enabled=False),) + p.constraints[1:])
    assert not scope_mask(off, 8)[:, 0].any() and not scope_mask(off, 8, "uniform")[:, 0].any()
    with pytest.raises(ValueError):
        scope_mask(p, 8, mode="everything")


def test_spatial_cost_numbers():
    p = _program_for_scopes()
    T = 8
    v = np.full((T, 4), -1.0)
    v[1, 0] = 0.5  # goal of stage 1, in scope
    v[0, 0] = 9.0  # not in scope (goal counts only at t = 1)
    v[[0, 1], 1] = [0.1, 0.2]  # path of stage 1
    v[7, 2] = -0.3  # satisfied goal
    v[4, 3] = 0.3
    c = spatial_cost(p, v, scope_mask(p, T), rollout=3)
    assert c.rollout == 3
    assert c.per_constraint == pytest.approx(
        {"stage1_subgoal_constraint1": 0.25, "stage1_path_constraint1": 0.05, "stage2_subgoal_constraint1": 0.0,
         "stage2_path_constraint1": 0.09}
    )
    assert c.total == pytest.approx(0.39)
    viol = {x.constraint: x for x in c.violations}
    assert set(viol) == {"stage1_subgoal_constraint1", "stage1_path_constraint1", "stage2_path_constraint1"}
    assert viol["stage1_path_constraint1"].timesteps == (0, 1) and viol["stage1_path_constraint1"].max_value == 0.2
    assert viol["stage2_path_constraint1"].cost == pytest.approx(0.09)
    uni = spatial_cost(p, v, scope_mask(p, T, "uniform"))
    assert uni.per_constraint["stage1_subgoal_constraint1"] == pytest.approx(81.25)
    v[3, 3] = np.nan
    v[2, 0] = np.nan  # outside the goal's scope: reported, not counted
    bad = spatial_cost(p, v, scope_mask(p, T), errors={"stage2_path_constraint1": "stage2_path_constraint1: boom"})
    assert math.isinf(bad.total) and math.isinf(bad.per_constraint["stage2_path_constraint1"])
    assert "boom" in bad.errors["stage2_path_constraint1"] and "t = 3" in bad.errors["stage2_path_constraint1"]
    assert "not counted" in bad.errors["stage1_subgoal_constraint1"]
    assert bad.per_constraint["stage1_subgoal_constraint1"] == pytest.approx(0.25)


REKEP = {
    "stage1_subgoal_constraints.txt": (
        'def stage1_subgoal_constraint1(end_effector, keypoints):\n'
        '    """Align the end-effector with the pen."""\n'
        '    return np.linalg.norm(end_effector - keypoints[1])\n'
    ),
    "stage2_subgoal_constraints.txt": (
        'def up(v):\n    return np.linalg.norm(np.cross(v, np.array([0, 0, 1])))\n\n'
        'def stage2_subgoal_constraint1(end_effector, keypoints):\n'
        '    """The pen is upright."""\n'
        '    # a comment inside the function survives\n'
        '    return up(keypoints[1] - keypoints[0])\n'
    ),
    "stage2_path_constraints.txt": (
        'def stage2_path_constraint1(end_effector, keypoints):\n'
        '    """The robot must still be grasping the pen."""\n'
        '    return get_grasping_cost_by_keypoint_idx(1)\n'
    ),
    "stage3_path_constraints.txt": (
        'def up(v):\n    return np.linalg.norm(np.cross(v, np.array([0, 0, 1])))\n\n'
        'def stage3_path_constraint1(end_effector, keypoints):\n'
        '    """Keep it upright."""\n'
        '    return up(keypoints[1] - keypoints[0]) - 0.1\n'
    ),
}
META = {
    "init_keypoint_positions": [[0.1, 0.0, 0.0], [0.1, 0.0, 0.1], [0.3, 0.2, 0.0]],
    "num_keypoints": 3,
    "num_stages": 3,
    "grasp_keypoints": [1, -1, -1],
    "release_keypoints": [-1, -1, 1],
}


def _write_rekep(folder):
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in REKEP.items():
        (folder / name).write_text(text)
    (folder / "metadata.json").write_text(json.dumps(META))


def test_rekep_import_export_round_trip(tmp_path):
    _write_rekep(tmp_path / "a")
    source, meta = import_rekep(tmp_path / "a")
    assert meta == META and source.count("def up(") == 1
    p = parse_program(source, metadata=meta, origin="import")
    assert p.program_error is None
    assert p.names == ("stage1_subgoal_constraint1", "stage2_subgoal_constraint1", "stage2_path_constraint1", "stage3_path_constraint1")
    assert p.num_stages == 3 and p.grasp_keypoint == 1
    export_rekep(p, meta, tmp_path / "b")
    for name, text in REKEP.items():
        assert (tmp_path / "b" / name).read_text() == text  # helpers inlined into every file that uses them
    source2, meta2 = import_rekep(tmp_path / "b")
    assert meta2 == meta and source2 == source
    q = parse_program(source2, metadata=meta2)
    assert q.constraints == p.constraints


def test_check_program(tmp_path):
    _write_rekep(tmp_path / "ok")
    report = check_program(tmp_path / "ok")
    assert report.ok and len(report.rows) == 4
    assert report.rows[0].value == pytest.approx(0.1) and report.ee == (0.1, 0.0, 0.0)
    assert report.rows[2].value == 1.0  # nothing is grasped at check time
    d = report.to_dict()
    assert d["ok"] is True and json.dumps(d)
    assert "OK" in report.format_text()
    bad = tmp_path / "bad.py"
    bad.write_text("def goal_a(end_effector, keypoints):\n    return keypoints[0]\n")
    r2 = check_program(bad, keypoints=np.zeros((2, 3)))
    assert not r2.ok and "ndarray of shape (3,)" in r2.rows[0].error and "NOT OK" in r2.format_text()
    assert not check_program(bad).ok  # no keypoints anywhere
    assert not check_program("import os\n", keypoints=np.zeros((2, 3))).ok
