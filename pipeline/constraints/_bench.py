"""`emboalign-viz bench rescore`: recompute the spatial costs of N lifted rollouts after an edit."""

from __future__ import annotations

import statistics
import time

import numpy as np

from ._cost import scope_mask, spatial_costs
from ._parse import parse_program
from ._sandbox import Sandbox, SandboxConfig

# A ReKep-style program written as scalar code: norms without axis, np.dot, np.cross, np.mean over a
# slice, Python max/abs, `if` statements (one with an early return) and the grasp helper.
BENCH_PROGRAM = '''
def stage1_subgoal_constraint1(end_effector, keypoints):
    """The gripper reaches the pen's middle."""
    return np.linalg.norm(end_effector - keypoints[1]) - OFFSET

def stage1_path_constraint1(end_effector, keypoints):
    """The pen stays upright."""
    pen = keypoints[1] - keypoints[0]
    return np.linalg.norm(np.cross(pen, np.array([0, 0, 1]))) / (np.linalg.norm(pen) + 1e-9) - 0.2

def stage2_subgoal_constraint1(end_effector, keypoints):
    """The pen tip is 10 cm above the holder's centre."""
    center = np.mean(keypoints[3:7], axis=0)
    target = center + np.array([0, 0, 0.1])
    return np.linalg.norm(keypoints[1] - target) - 0.03

def stage2_subgoal_constraint2(end_effector, keypoints):
    """The pen points down."""
    v = keypoints[0] - keypoints[1]
    cos = np.dot(v, np.array([0, 0, -1])) / (np.linalg.norm(v) + 1e-9)
    if cos > 0.9:
        cost = 0.0
    else:
        cost = 0.9 - cos
    return cost

def stage2_path_constraint1(end_effector, keypoints):
    """The pen stays above the table."""
    height = keypoints[1][2] - keypoints[8][2]
    if height < 0.05:
        return 0.05 - height
    return -height

def stage2_path_constraint2(end_effector, keypoints):
    """The pen stays in the gripper."""
    return get_grasping_cost_by_keypoint_idx(1) + max(0.0, abs(end_effector[0] - keypoints[1][0]) - 0.05)
'''
BENCH_METADATA = {"num_stages": 2, "grasp_keypoints": [1, -1], "release_keypoints": [-1, 1]}


def _source(edit: int) -> str:
    return f"OFFSET = {0.02 + 0.001 * edit!r}\n" + BENCH_PROGRAM


def _rollouts(n: int, t: int, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    start = rng.uniform([-0.2, -0.3, 0.0], [0.6, 0.3, 0.3], size=(n, 1, k, 3))
    steps = rng.normal(0.0, 0.01, size=(n, t, k, 3))
    kp = start + np.cumsum(steps, axis=1)
    ee = kp[:, :, 1] + rng.normal(0.0, 0.01, size=(n, t, 3))
    return ee, kp


def _loop_values(source: str, ee: np.ndarray, kp: np.ndarray, grasped: np.ndarray, names) -> np.ndarray:
    """Trusted in-process baseline: every constraint called once per (rollout, timestep)."""
    g = {"np": np, "get_grasping_cost_by_keypoint_idx": lambda i: 0 if grasped[i] else 1}
    exec(compile(source, "<bench>", "exec"), g)  # noqa: S102 - the bench program is our own text
    fns = [g[n] for n in names]
    n, t = ee.shape[:2]
    out = np.empty((n, t, len(fns)))
    for i in range(n):
        for j in range(t):
            e, k = ee[i, j], kp[i, j]
            for c, fn in enumerate(fns):
                out[i, j, c] = float(fn(e, k))
    return out


def _costs(program, values: np.ndarray) -> list[float]:
    mask = scope_mask(program, values.shape[1])
    return [c.total for c in spatial_costs(program, values, mask)]


def bench_rescore(n: int = 32, t: int = 48, repeats: int = 5, k: int = 12) -> dict:
    """Time one full recompute of N rollouts' costs through the sandbox against a Python loop.

    One recompute = parse the edited program (a new version), compile, verify and evaluate it in the
    worker on all N*T rows in one round trip, then Eq. 2 per rollout. The baseline calls the same
    functions once per (rollout, timestep) in this process on trusted exec'd code, then the same Eq. 2.
    """
    ee, kp = _rollouts(n, t, k)
    grasped = np.zeros(k, bool)
    grasped[[0, 1]] = True
    times, cached, base_times = [], [], []
    equal = exact = True
    max_diff = 0.0
    vectorized = True
    with Sandbox(SandboxConfig()) as sb:
        sb.evaluate(parse_program(_source(-1), metadata=BENCH_METADATA), ee[0], kp[0], grasped)  # worker warm
        for r in range(repeats):
            src = _source(r)
            t0 = time.perf_counter()
            program = parse_program(src, version=r + 2, parent_version=r + 1, origin="edit", metadata=BENCH_METADATA)
            res = sb.evaluate(program, ee.reshape(n * t, 3), kp.reshape(n * t, k, 3), grasped)
            values = res.values.reshape(n, t, -1)
            costs = _costs(program, values)
            times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            res2 = sb.evaluate(program, ee.reshape(n * t, 3), kp.reshape(n * t, k, 3), grasped)
            _costs(program, res2.values.reshape(n, t, -1))
            cached.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            ref = _loop_values(src, ee, kp, grasped, program.names)
            ref_costs = _costs(program, ref)
            base_times.append(time.perf_counter() - t0)
            vectorized &= res.vectorized and not res.errors
            equal &= bool(np.allclose(values, ref, rtol=1e-12, atol=1e-12)) and np.allclose(costs, ref_costs, rtol=1e-12)
            exact &= bool(np.array_equal(values, ref))
            max_diff = max(max_diff, float(np.max(np.abs(values - ref))))
    ms = statistics.median(times) * 1e3
    base = statistics.median(base_times) * 1e3
    return {
        "ms": round(ms, 3),
        "ms_same_version": round(statistics.median(cached) * 1e3, 3),
        "baseline_ms": round(base, 3),
        "speedup": round(base / ms, 2),
        "n": n,
        "t": t,
        "constraints": len(program.names),
        "keypoints": k,
        "equal": bool(equal),
        "bit_exact": bool(exact),
        "max_abs_diff": max_diff,
        "vectorized": bool(vectorized),
        "baseline": "in-process Python loop over (rollout, timestep) on trusted exec'd code, real numpy",
    }
