"""`emboalign-viz bench rescore`: recompute the spatial costs of N lifted rollouts after an edit."""

from __future__ import annotations

import statistics
import time

import numpy as np

from pipeline.constraints.cost import scope_mask, spatial_costs
from pipeline.constraints.parse import parse_program
from pipeline.constraints.sandbox.host import Sandbox
from pipeline.constraints.sandbox.records import SandboxConfig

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


def _body_edit_source(edit: int) -> str:
    """An edit inside one def's body (the holder height), not of a module constant."""
    return _source(-1).replace("target = center + np.array([0, 0, 0.1])", f"target = center + np.array([0, 0, {0.1 + 0.001 * edit!r}])")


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

    One recompute = parse the edited program (a new version), validate, compile, load, verify and
    evaluate it in the worker on all N*T rows in one round trip, then Eq. 2 for every rollout. The
    lifted rollouts were uploaded to the worker once when they were made (`Sandbox.put_inputs`), so an
    edit sends the program and a reference only. The baseline calls the same functions once per
    (rollout, timestep) in this process on trusted exec'd code, then the same Eq. 2.

    Also reported: `ms_same_version` (the same program again), `ms_arrays` (an edit, sending the
    arrays with `Sandbox.evaluate` as before) and `ms_body_edit` (an edit inside a def, not of a
    module constant).
    """
    ee, kp = _rollouts(n, t, k)
    grasped = np.zeros(k, bool)
    grasped[[0, 1]] = True
    times, cached, base_times, array_times, body_times = [], [], [], [], []
    equal = exact = True
    max_diff = 0.0
    vectorized = True
    flat_ee, flat_kp = ee.reshape(n * t, 3), kp.reshape(n * t, k, 3)
    version = 1
    with Sandbox(SandboxConfig()) as sb:
        inputs = sb.put_inputs(ee, kp, key="bench-rollouts")  # once, when the rollouts are lifted
        sb.rescore(parse_program(_source(-1), metadata=BENCH_METADATA), inputs, grasped)  # worker warm

        def timed_resident_edit(src: str, version: int, into: list) -> tuple:
            """Parse an edited program and re-score the resident rollouts; time it into `into`."""
            t0 = time.perf_counter()
            program = parse_program(src, version=version, parent_version=version - 1, origin="edit", metadata=BENCH_METADATA)
            rs = sb.rescore(program, inputs, grasped)
            values = rs.result.values.reshape(n, t, -1)
            costs = [c.total for c in rs.costs]
            into.append(time.perf_counter() - t0)
            return (src, program, rs.result, values, costs)

        for r in range(repeats):
            checks = []
            # An edit: new version, resident rollouts.
            version += 1
            checks.append(timed_resident_edit(_source(r), version, times))
            program = checks[-1][1]
            # The same version again.
            t0 = time.perf_counter()
            sb.rescore(program, inputs, grasped)
            cached.append(time.perf_counter() - t0)
            # An edit sending the arrays (`evaluate`, as `rollout_costs` does today).
            src = _source(r + repeats)
            version += 1
            t0 = time.perf_counter()
            program = parse_program(src, version=version, parent_version=version - 1, origin="edit", metadata=BENCH_METADATA)
            res = sb.evaluate(program, flat_ee, flat_kp, grasped)
            values = res.values.reshape(n, t, -1)
            costs = _costs(program, values)
            array_times.append(time.perf_counter() - t0)
            checks.append((src, program, res, values, costs))
            # An edit inside a def's body.
            version += 1
            checks.append(timed_resident_edit(_body_edit_source(r), version, body_times))
            # The baseline, on the first edit's program.
            src0, program0 = checks[0][0], checks[0][1]
            t0 = time.perf_counter()
            ref = _loop_values(src0, ee, kp, grasped, program0.names)
            ref_costs = _costs(program0, ref)
            base_times.append(time.perf_counter() - t0)
            for i, (src, program, res, values, costs) in enumerate(checks):
                if i:
                    ref = _loop_values(src, ee, kp, grasped, program.names)
                    ref_costs = _costs(program, ref)
                vectorized &= res.vectorized and not res.errors
                equal &= bool(np.allclose(values, ref, rtol=1e-12, atol=1e-12)) and np.allclose(costs, ref_costs, rtol=1e-12)
                exact &= bool(np.array_equal(values, ref)) and costs == ref_costs
                max_diff = max(max_diff, float(np.max(np.abs(values - ref))))
    ms = statistics.median(times) * 1e3
    base = statistics.median(base_times) * 1e3
    arrays = statistics.median(array_times) * 1e3
    return {
        "ms": round(ms, 3),
        "ms_same_version": round(statistics.median(cached) * 1e3, 3),
        "ms_arrays": round(arrays, 3),
        "ms_body_edit": round(statistics.median(body_times) * 1e3, 3),
        "baseline_ms": round(base, 3),
        "speedup": round(base / ms, 2),
        "speedup_arrays": round(base / arrays, 2),
        "n": n,
        "t": t,
        "constraints": len(program.names),
        "keypoints": k,
        "equal": bool(equal),
        "bit_exact": bool(exact),
        "max_abs_diff": max_diff,
        "vectorized": bool(vectorized),
        "baseline": "in-process Python loop over (rollout, timestep) on trusted exec'd code, real numpy",
        "inputs": "rollouts resident in the worker (Sandbox.put_inputs once); ms_arrays sends them per call",
    }
