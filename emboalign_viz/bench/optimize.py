"""Benchmark of the Eq. 6 solver: ours against plain SciPy SLSQP with finite differences.

`emboalign-viz bench optimize` runs `bench_optimize`; both solvers minimise the same objective from
the same start to the same tolerance, and the result reports the ratio of their wall times.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np
from scipy.optimize import minimize

from pipeline.constraints import parse_program
from pipeline.core.config import OptimizeConfig
from pipeline.core.geometry import make_pose, rotvec_to_matrix
from pipeline.core.types import Trajectory
from pipeline.optimize import ConstraintEvaluator, optimize
from pipeline.optimize.problem import Problem


class CountingEvaluator:
    """Wraps a batch evaluator, counting calls and configurations; optional latency per call.

    `latency_s` mimics the sandbox worker's IPC round trip (0 by default).
    """

    def __init__(self, evaluator: ConstraintEvaluator, latency_s: float = 0.0) -> None:
        self.evaluator = evaluator
        self.latency_s = float(latency_s)
        self.calls = 0
        self.configs = 0

    def __call__(self, ee: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        self.calls += 1
        self.configs += int(ee.shape[0])
        if self.latency_s > 0.0:
            time.sleep(self.latency_s)
        return self.evaluator(ee, keypoints)


BENCH_NAMES: tuple[str, ...] = (
    "block_on_target",
    "block_upright_at_goal",
    "block_above_table",
    "avoid_bottle",
    "block_upright_while_carried",
    "below_max_height",
)
BENCH_SCOPES: tuple[str, ...] = ("goal", "goal", "path", "path", "path", "path")

# The same six constraints as a constraint program (ReKep signature), for benchmarking the real
# sandbox evaluator on `bench_problem`: `bench_optimize(evaluator_factory=...)`.
BENCH_PROGRAM = '''
def block_on_target(end_effector, keypoints):
    """The block's bottom (3) is within 1 cm of the target's top (4)."""
    return np.linalg.norm(keypoints[3] - keypoints[4]) - 0.01


def block_upright_at_goal(end_effector, keypoints):
    """At the goal the block's top (0) is within 5 mm horizontally of its bottom (3)."""
    return np.linalg.norm(keypoints[0, :2] - keypoints[3, :2]) - 0.005


def block_above_table(end_effector, keypoints):
    """The block's bottom (3) stays above the table."""
    return -keypoints[3, 2] - 0.002


def avoid_bottle(end_effector, keypoints):
    """The gripper stays 7 cm from the bottle's axis (7)."""
    return 0.07 - np.linalg.norm(end_effector[:2] - keypoints[7, :2])


def block_upright_while_carried(end_effector, keypoints):
    """While carried the block tilts less than 4 mm over its height."""
    return np.linalg.norm(keypoints[0, :2] - keypoints[3, :2]) - 0.004


def below_max_height(end_effector, keypoints):
    """The block's bottom stays below 25 cm."""
    return keypoints[3, 2] - 0.25
'''


def bench_evaluator(ee: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Six ReKep-style constraints of the benchmark's stack-on-target task, batched: (B,3),(B,K,3) -> (B,6).

    Keypoints: 0 block top centre, 1-2 block top edges, 3 block bottom centre (grasped, 0-3);
    4 target top centre, 5 target edge, 6 bottle top, 7 bottle base.
    """
    k = keypoints
    tilt = np.linalg.norm(k[:, 0, :2] - k[:, 3, :2], axis=-1)
    return np.stack(
        [
            np.linalg.norm(k[:, 3] - k[:, 4], axis=-1) - 0.01,
            tilt - 0.005,
            -k[:, 3, 2] - 0.002,
            0.07 - np.linalg.norm(ee[:, :2] - k[:, 7, :2], axis=-1),
            tilt - 0.004,
            k[:, 3, 2] - 0.25,
        ],
        axis=-1,
    )


def bench_problem(T: int = 48, seed: int = 0) -> dict:
    """A deterministic synthetic Eq. 6 problem: a noisy retargeted carry of a block onto a target.

    Returns xi0, keypoints (K,3), grasped (K,), mask (T,6), names, and the plain evaluator.
    """
    if T < 3:
        raise ValueError(f"T must be >= 3, got {T}.")
    rng = np.random.default_rng(seed)
    block = np.array([0.35, -0.15, 0.025])
    target = np.array([0.40, 0.15, 0.025])
    bottle = np.array([0.36, 0.0, 0.0])
    keypoints = np.array(
        [
            block + [0, 0, 0.025],
            block + [0.025, 0, 0.025],
            block + [0, 0.025, 0.025],
            block - [0, 0, 0.025],
            target + [0, 0, 0.025],
            target + [0.025, 0, 0.025],
            bottle + [0, 0, 0.15],
            bottle,
        ]
    )
    grasped = np.array([True] * 4 + [False] * 4)
    R_grasp = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x closing, z down
    T_world_grasp = make_pose(R_grasp, block)
    s = np.linspace(0.0, 1.0, T)
    move = (target + [0, 0, 0.05]) - block  # block bottom onto target top
    disp = np.outer(0.5 * (1 - np.cos(np.pi * s)), move)
    disp[:, 2] += 0.19 * np.sin(np.pi * s) ** 2  # lift over the way
    disp[:, 0] -= 0.085 * np.sin(np.pi * s) ** 2  # swing around the bottle
    noise = rng.normal(0.0, 0.006, size=(T, 3)) * s[:, None] ** 0.5
    noise[-1] += [0.012, -0.015, 0.01]  # the video's placement error at the goal
    rv = rng.normal(0.0, 0.08, size=(T, 3)) * s[:, None]
    T_world_obj = make_pose(rotvec_to_matrix(rv), disp + noise)
    T_world_obj[0] = np.eye(4)
    xi0 = Trajectory(
        T_world_ee=T_world_obj @ T_world_grasp,
        T_world_obj=T_world_obj,
        fit_residual=np.zeros(T),
        source="retarget:bench",
    )
    mask = np.zeros((T, len(BENCH_NAMES)), dtype=bool)
    for c, scope in enumerate(BENCH_SCOPES):
        if scope == "goal":
            mask[-1, c] = True
        else:
            mask[:, c] = True
    return {
        "xi0": xi0,
        "keypoints": keypoints,
        "grasped": grasped,
        "mask": mask,
        "names": BENCH_NAMES,
        "evaluator": bench_evaluator,
    }


def baseline_slsqp(
    xi0: Trajectory,
    keypoints_xyz: np.ndarray,
    grasped: np.ndarray,
    evaluator: ConstraintEvaluator,
    mask: np.ndarray,
    config: OptimizeConfig,
):
    """Plain SLSQP, scipy's finite-difference gradient (jac=None), on the same Eq. 6 objective.

    Same variables (t >= 1, frame 0 is the grasp), bounds, start and ftol as `optimize`.
    Returns (scipy OptimizeResult, objective at the result).
    """
    prob = Problem(xi0, np.asarray(keypoints_xyz, float), np.asarray(grasped, bool), evaluator, mask, config)
    Z0 = prob.z0.copy()

    def full(x: np.ndarray) -> np.ndarray:
        Z = Z0.copy()
        Z[1:] = x.reshape(-1, 6)
        return Z

    x0 = np.clip(Z0[1:], 0.0, 1.0).ravel()
    res = minimize(
        lambda x: prob.value_only(full(x)),
        x0,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * x0.size,
        options={"ftol": config.ftol, "maxiter": config.maxiter},
    )
    return res, prob.value_only(full(res.x))


def bench_optimize(
    T: int = 48,
    repeats: int = 1,
    evaluator_factory: Callable[[Any, np.ndarray], ConstraintEvaluator] | None = None,
    latency_s: float = 0.0,
    config: OptimizeConfig | None = None,
) -> dict:
    """Time `optimize` against `baseline_slsqp` on `bench_problem(T)`; best of `repeats` each.

    Args:
        T: timesteps.
        repeats: runs of each solver; the fastest is reported.
        evaluator_factory: `(program, grasped) -> evaluator`, called once per run with
            `BENCH_PROGRAM` parsed by `pipeline.constraints.parse_program` and the (K,) grasped
            mask, e.g. `lambda program, grasped: sandbox.evaluator(program, grasped)`. None: the
            numpy `bench_evaluator` in process.
        latency_s: extra seconds per evaluator call (mimics IPC), 0 by default.
        config: solver settings (the defaults of `OptimizeConfig` when None).

    Returns:
        speedup, times, final objectives and both solvers' iteration and evaluator-call counts.
    """
    config = config or OptimizeConfig()
    problem = bench_problem(T)
    if evaluator_factory is None:
        def factory() -> ConstraintEvaluator:
            return bench_evaluator
    else:
        program = parse_program(BENCH_PROGRAM, origin="edit", backend="bench")
        if tuple(program.names) != BENCH_NAMES:
            raise ValueError(f"BENCH_PROGRAM parsed to constraints {program.names}; expected {BENCH_NAMES}")

        def factory() -> ConstraintEvaluator:
            return evaluator_factory(program, problem["grasped"])

    args = (problem["xi0"], problem["keypoints"], problem["grasped"])
    # One call outside the timing: a sandboxed evaluator compiles and checks the program on its
    # first call, a one-time cost that would otherwise fall on whichever solver runs first.
    factory()(problem["xi0"].T_world_ee[:1, :3, 3], np.asarray(problem["keypoints"])[None])
    ours_t, base_t = np.inf, np.inf
    for _ in range(max(1, repeats)):
        ev = CountingEvaluator(factory(), latency_s)
        t0 = time.perf_counter()
        _, trace = optimize(*args, ev, problem["mask"], problem["names"], config)
        ours_t = min(ours_t, time.perf_counter() - t0)
        ours_calls = ev.calls
        ev_b = CountingEvaluator(factory(), latency_s)
        t0 = time.perf_counter()
        res, base_obj = baseline_slsqp(*args, ev_b, problem["mask"], config)
        base_t = min(base_t, time.perf_counter() - t0)
        base_calls = ev_b.calls
    return {
        "speedup": base_t / ours_t,
        "ours_s": ours_t,
        "baseline_s": base_t,
        "ours_obj": float(trace.objective[-1]),
        "baseline_obj": float(base_obj),
        "start_obj": float(trace.objective[0]),
        "ours": {
            "method": trace.params["method"],
            "tol": float(config.ftol),
            "nit": trace.nit,
            "nfev": trace.nfev,
            "njev": trace.njev,
            "evaluator_calls": ours_calls,
        },
        "baseline": {
            "method": "SLSQP (scipy, jac=None: 2-point finite differences)",
            "tol": float(config.ftol),
            "nit": int(res.nit),
            "nfev": int(res.nfev),
            "njev": int(res.njev),
            "evaluator_calls": base_calls,
        },
        "T": T,
        "constraints": len(problem["names"]),
        "latency_s": latency_s,
    }
