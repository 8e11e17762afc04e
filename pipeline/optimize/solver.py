"""Eq. 6: constraint-based refinement of the retargeted trajectory, every iterate recorded.

`optimize` minimises the constraint cost of the trajectory plus lambda times its distance from xi0
(the objective and its normalised variables are written down in `pipeline.optimize.problem`) with
SLSQP, under the workspace box as bounds.

Frame 0 is the grasp itself: the gripper closes there on the object as observed, so xi_0 is held
at xi0_0 and only t >= 1 are variables (the trace still has all T rows). Timesteps whose in-scope
constraints are all satisfied at xi0 are at their block's global minimum (f_t >= 0 and
f_t(xi0_t) = 0) and are held there too.

Two strategies solve the rest: "blockwise" (`blockwise.py`, the default) one small SLSQP problem
per timestep through SciPy's private SLSQP core, and "joint" (`joint.py`) one SLSQP problem over all
free variables through SciPy's public `minimize`. When the private core does not match the
installed SciPy (`slsqp_core.CORE_OK`), "blockwise" falls back to "joint" with a RuntimeWarning.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy

from pipeline.core.config import OptimizeConfig
from pipeline.core.context import StageContext
from pipeline.core.geometry import invert_pose
from pipeline.core.types import OptTrace, Trajectory
from pipeline.optimize import slsqp_core
from pipeline.optimize.blockwise import solve_blockwise
from pipeline.optimize.joint import solve_joint
from pipeline.optimize.problem import ConstraintEvaluator, Problem, check_inputs
from pipeline.optimize.record import Recorder, SolveResult

METHOD = "SLSQP-blockwise+batched-fd"
METHOD_JOINT = "SLSQP-joint+batched-fd"


def optimize(
    xi0: Trajectory,
    keypoints_xyz: np.ndarray,
    grasped: np.ndarray,
    evaluator: ConstraintEvaluator,
    mask: np.ndarray,
    names: tuple[str, ...],
    config: OptimizeConfig,
    ctx: StageContext | None = None,
    *,
    solver: str = "blockwise",
    scene_xyz: np.ndarray | None = None,
) -> tuple[Trajectory, OptTrace]:
    """Solve Eq. 6 from xi0 with SLSQP and a batched finite-difference gradient.

    Args:
        xi0: the initial trajectory (retargeted or heuristic); xi0.T_world_ee[0] is the grasp.
        keypoints_xyz: (K, 3) observation keypoints, world.
        grasped: (K,) bool, the keypoints on the grasped object.
        evaluator: (ee (B,3), keypoints (B,K,3)) -> (B,C) float64 constraint values, nan = error.
        mask: (T, C) bool, True where constraint c counts at timestep t.
        names: (C,) constraint names, in the evaluator's column order.
        config: solver settings and the workspace box.
        ctx: progress and cancellation.
        solver: "blockwise" (default): Eq. 6 is a sum of per-timestep terms, so it is solved as one
            6-variable SLSQP problem per timestep, all advanced in lockstep with one batched
            evaluator call per round. It drives SciPy's private SLSQP core; when that does not
            match the installed SciPy it falls back to "joint" with a RuntimeWarning and says so
            in the trace. "joint": one SLSQP problem over all timesteps' variables, value and
            batched gradient shared per evaluator call. `trace.params["method"]` names the one
            that ran (`METHOD` or `METHOD_JOINT`).
        scene_xyz: (T, K, 3) where the keypoints not on the grasped object are at each timestep (the
            rollout's lifted tracks when xi0 was retargeted from it); None: where `keypoints_xyz` puts them.

    Returns:
        The optimized trajectory (source "optimized") and the trace of every iterate.
    """
    if solver not in ("blockwise", "joint"):
        raise ValueError(f"solver: expected 'blockwise' or 'joint', got {solver!r}")
    ctx = ctx or StageContext()
    kp, g, m = check_inputs(xi0, keypoints_xyz, grasped, mask, names, scene_xyz)
    ctx.check()
    t_start = time.perf_counter()
    prob = Problem(xi0, kp, g, evaluator, m, config, scene_xyz)
    T = prob.T
    Z0 = prob.z0.copy()
    notes: list[str] = []
    outside = np.nonzero(((Z0 < 0.0) | (Z0 > 1.0)).any(axis=1))[0]
    if len(outside):
        notes.append(f"xi0 leaves the workspace box at {len(outside)} timestep(s); clipped to the box")

    # One call at xi0: row 0 of the trace, and which timesteps are violated at all.
    hinge0 = prob.hinge_costs(Z0, np.arange(T))
    free_t = np.nonzero(hinge0.sum(axis=1) > 0.0)[0]
    free_t = free_t[free_t >= 1]
    held = T - len(free_t)

    rec = Recorder(prob, config, ctx)
    rec.add(Z0, float(hinge0.sum()), hinge0.sum(axis=0))
    if solver == "blockwise" and not slsqp_core.CORE_OK:
        solver = "joint"
        warnings.warn(
            f"scipy {scipy.__version__}: its private SLSQP core does not match what the blockwise Eq. 6 "
            f"solver relies on ({slsqp_core.CORE_REASON}); solving jointly with scipy.optimize.minimize",
            RuntimeWarning,
            stacklevel=2,
        )
        notes.append(f"scipy {scipy.__version__}'s private SLSQP core does not match: solved jointly")
    if not len(free_t):
        res = SolveResult(Z0, "xi0 satisfies every constraint in scope; nothing to do", True, 0, 0, 0)
    elif solver == "blockwise":
        res = solve_blockwise(prob, Z0, free_t, hinge0[0], config, rec, ctx)
    else:
        res = solve_joint(prob, Z0, free_t, config, rec, ctx)
    if prob.nan_seen:
        bad = ", ".join(names[c] for c in sorted(prob.nan_seen))
        notes.append(f"constraint(s) {bad} returned an error (nan) somewhere; counted as 0 there")
    notes.append(f"{len(free_t)} of {T} timesteps optimized, {held} held at xi0 (satisfied or the grasp)")
    ctx.progress(1.0, f"done: {res.message}")

    iterates = np.stack(rec.Z)
    p_it, r_it = prob.decode(iterates)
    T_world_ee = prob.poses(res.Z)
    T_world_obj = T_world_ee @ invert_pose(prob.T_world_grasp)
    traj = Trajectory(
        T_world_ee=T_world_ee,
        T_world_obj=T_world_obj,
        fit_residual=np.asarray(xi0.fit_residual, dtype=np.float64).copy(),
        source="optimized",
    )
    trace = OptTrace(
        iterates=np.concatenate([p_it, r_it], axis=-1),
        objective=np.asarray(rec.obj, dtype=np.float64),
        constraint_costs=np.stack(rec.per_c).astype(np.float64),
        fidelity=np.asarray(rec.fid, dtype=np.float64),
        constraint_names=tuple(names),
        message="; ".join([res.message] + notes),
        success=res.success,
        nit=res.nit,
        nfev=res.nfev,
        njev=res.njev,
        duration_s=time.perf_counter() - t_start,
        params={
            "lam": prob.lam,
            "w_rot": prob.w_rot,
            "ftol": float(config.ftol),
            "maxiter": int(config.maxiter),
            "fd_step": prob.h,
            "method": METHOD if solver == "blockwise" else METHOD_JOINT,
            "evaluator_calls": prob.calls,
            "evaluated_configs": prob.configs,
            "free_timesteps": [int(t) for t in free_t],
            "workspace_min": list(map(float, config.workspace_min)),
            "workspace_max": list(map(float, config.workspace_max)),
        },
    )
    return traj, trace
