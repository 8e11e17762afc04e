"""Eq. 6: constraint-based refinement of the retargeted trajectory, every iterate recorded.

Variables (DESIGN.md section 5c): per timestep t, xi_t = (p_t, r_t) with p_t the gripper position
(metres, world) and r_t a rotation vector (rad) relative to xi0_t's orientation, applied in the
world frame: R_t = Exp(r_t) @ R0_t. The solver sees them normalised to [0, 1]: the position by the
workspace box of `OptimizeConfig`, the rotation by +-pi (r = 0 maps to 0.5).

Objective:  sum_c sum_{t in scope(c)} max(0, c(ee_t, k_t))^2
            + lam * sum_t (||p_t - p0_t||^2 + w_rot ||r_t||^2)

k_t: the grasped object's keypoints are fixed in the gripper frame, k_ee = inv(T_world_grasp) k_obs
with T_world_grasp = xi0_0 (the grasp pose at t = 0), and follow the gripper, k_t = T(xi_t) k_ee;
all other keypoints stay where the observation put them. ee_t = p_t.

Frame 0 is the grasp itself: the gripper closes there on the object as observed, so xi_0 is held
at xi0_0 and only t >= 1 are variables (the trace still has all T rows).

Speed: the objective is a sum of per-timestep terms f_t(xi_t) with no coupling between timesteps,
so Eq. 6 is solved exactly as one 6-variable SLSQP problem per timestep (solver="blockwise"), all
advanced in lockstep through scipy's reverse-communication SLSQP core: each round, every problem
that needs a new point contributes 1 + 6 configurations (value and forward finite differences) to
ONE batched evaluator call (the sandbox IPC, the expensive unit); the fidelity gradient is analytic,
and a gradient request at an already evaluated point costs nothing. Timesteps whose in-scope
constraints are all satisfied at xi0 are at their block's global minimum (f_t >= 0 and
f_t(xi0_t) = 0) and are held there. solver="joint" runs one SLSQP problem over all free variables
with the same batched value-and-gradient call, for comparison and for scipy < 1.16.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
from scipy.optimize import minimize

from pipeline.core.config import OptimizeConfig
from pipeline.core.context import StageContext
from pipeline.core.geometry import invert_pose, make_pose, rotvec_to_matrix, transform_points
from pipeline.core.types import Grasp, OptTrace, Trajectory

BatchEvaluator = Callable[[np.ndarray, np.ndarray], np.ndarray]

METHOD = "SLSQP-blockwise+batched-fd"
METHOD_JOINT = "SLSQP-joint+batched-fd"

try:  # scipy >= 1.16: the reverse-communication SLSQP core that minimize(method="SLSQP") drives
    from scipy.optimize._slsqplib import slsqp as _slsqp_core
except ImportError:  # older scipy: the joint solver is used instead
    _slsqp_core = None


class _Problem:
    """The Eq. 6 objective in normalised variables, with one evaluator call per new point."""

    def __init__(
        self,
        xi0: Trajectory,
        keypoints_xyz: np.ndarray,
        grasped: np.ndarray,
        evaluator: BatchEvaluator,
        mask: np.ndarray,
        config: OptimizeConfig,
    ) -> None:
        self.evaluator = evaluator
        self.mask = mask.astype(bool)
        self.config = config
        self.lam = float(config.lam)
        self.w_rot = float(config.w_rot)
        self.h = float(config.fd_step)
        self.lo = np.asarray(config.workspace_min, dtype=np.float64)
        self.span = np.asarray(config.workspace_max, dtype=np.float64) - self.lo
        if np.any(self.span <= 0):
            raise ValueError(
                f"config.optimize.workspace_max must exceed workspace_min on every axis, got "
                f"{config.workspace_min} .. {config.workspace_max}"
            )
        self.rot_span = 2.0 * np.pi
        Ts = xi0.T_world_ee
        self.T = Ts.shape[0]
        self.R0 = Ts[:, :3, :3].copy()
        self.p0 = Ts[:, :3, 3].copy()
        self.T_world_grasp = Ts[0].copy()
        self.keypoints = np.asarray(keypoints_xyz, dtype=np.float64)
        self.grasped = np.asarray(grasped, dtype=bool)
        self.z0 = self.encode(self.p0, np.zeros_like(self.p0))
        self.k_ee = transform_points(invert_pose(self.T_world_grasp), self.keypoints[self.grasped])
        self.C = self.mask.shape[1]
        self.calls = 0
        self.configs = 0
        self.nan_seen: set[int] = set()
        self._cache_x: np.ndarray | None = None
        self._cache: tuple[float, np.ndarray, np.ndarray] | None = None

    # --- variables -------------------------------------------------------------------------

    def encode(self, p: np.ndarray, r: np.ndarray) -> np.ndarray:
        """(T,3) positions and (T,3) rotation vectors -> (T,6) normalised variables."""
        return np.concatenate([(p - self.lo) / self.span, r / self.rot_span + 0.5], axis=-1)

    def decode(self, z: np.ndarray, tidx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(B,6) normalised at timesteps tidx (default all T) -> ((B,3) positions m, (B,3) rotvecs rad).

        Written as an offset from xi0 (p = p0 + (z - z0) * span, the same affine map as
        lo + z * span) so that z = z0 gives xi0 bit for bit.
        """
        z0 = self.z0 if tidx is None else self.z0[tidx]
        p0 = self.p0 if tidx is None else self.p0[tidx]
        return p0 + (z[..., :3] - z0[..., :3]) * self.span, (z[..., 3:] - 0.5) * self.rot_span

    def poses(self, z: np.ndarray) -> np.ndarray:
        """(T,6) normalised -> (T,4,4) gripper poses."""
        p, r = self.decode(z)
        return make_pose(rotvec_to_matrix(r) @ self.R0, p)

    # --- evaluation --------------------------------------------------------------------------

    def _hinge_costs(self, z: np.ndarray, tidx: np.ndarray) -> np.ndarray:
        """(B,6) normalised configs at timesteps tidx (B,) -> (B,C) in-scope squared hinges."""
        p, r = self.decode(z, tidx)
        R = rotvec_to_matrix(r) @ self.R0[tidx]
        kp = np.broadcast_to(self.keypoints, (len(tidx),) + self.keypoints.shape).copy()
        kp[:, self.grasped] = np.einsum("bij,gj->bgi", R, self.k_ee) + p[:, None, :]
        values = np.asarray(self.evaluator(p, kp), dtype=np.float64)
        self.calls += 1
        self.configs += len(tidx)
        if values.shape != (len(tidx), self.C):
            raise ValueError(
                f"evaluator returned shape {values.shape}; expected (B, C) = ({len(tidx)}, {self.C})"
            )
        bad = np.isnan(values) & self.mask[tidx]
        if bad.any():
            self.nan_seen.update(np.nonzero(bad.any(axis=0))[0].tolist())
        hinge = np.where(self.mask[tidx] & ~np.isnan(values), np.maximum(values, 0.0), 0.0)
        return hinge * hinge

    def fidelity(self, Z: np.ndarray) -> float:
        p, r = self.decode(Z)
        return float(np.sum((p - self.p0) ** 2) + self.w_rot * np.sum(r * r))

    def constraint_costs(self, Z: np.ndarray) -> np.ndarray:
        """(T,6) -> (C,) constraint cost of every constraint (one evaluator call)."""
        tidx = np.arange(self.T)
        return self._hinge_costs(Z, tidx).sum(axis=0)

    def value_and_grad(self, Z: np.ndarray, free_t: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Objective, its gradient wrt the (T,6) variables and the per-constraint costs (C,).

        One evaluator call: the base configuration of every timestep in scope plus six forward
        perturbations of each free one (backward where a step would leave [0, 1]).
        """
        active = self.mask.any(axis=1)
        base_t = np.nonzero(active)[0]
        grad_t = base_t[np.isin(base_t, free_t)]
        nb, ng = len(base_t), len(grad_t)
        steps = np.where(Z[grad_t] + self.h > 1.0, -self.h, self.h)  # (ng,6)
        pert = np.repeat(Z[grad_t], 6, axis=0)
        pert[np.arange(6 * ng), np.tile(np.arange(6), ng)] += steps.ravel()
        batch = np.concatenate([Z[base_t], pert], axis=0)
        tidx = np.concatenate([base_t, np.repeat(grad_t, 6)])
        G = np.zeros_like(Z)
        per_c = np.zeros(self.C)
        if len(tidx):
            hinge = self._hinge_costs(batch, tidx)
            per_c = hinge[:nb].sum(axis=0)
            g_base = hinge[:nb].sum(axis=1)
            g_pert = hinge[nb:].sum(axis=1).reshape(ng, 6)
            pos_in_base = np.searchsorted(base_t, grad_t)
            G[grad_t] = (g_pert - g_base[pos_in_base, None]) / steps
        p, r = self.decode(Z)
        G[:, :3] += self.lam * 2.0 * (p - self.p0) * self.span
        G[:, 3:] += self.lam * self.w_rot * 2.0 * r * self.rot_span
        f = float(per_c.sum() + self.lam * self.fidelity(Z))
        return f, G, per_c

    def blocks_value_and_grad(
        self, X: np.ndarray, tb: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-timestep objective f_t (nb,), gradient (nb,6) and per-constraint costs (nb,C).

        X (nb,6) holds one normalised xi per timestep tb (nb,); one evaluator call of 7 * nb.
        """
        nb = len(tb)
        steps = np.where(X + self.h > 1.0, -self.h, self.h)
        pert = np.repeat(X, 6, axis=0)
        pert[np.arange(6 * nb), np.tile(np.arange(6), nb)] += steps.ravel()
        hinge = self._hinge_costs(np.concatenate([X, pert]), np.concatenate([tb, np.repeat(tb, 6)]))
        per_c = hinge[:nb]
        g_base = per_c.sum(axis=1)
        G = (hinge[nb:].sum(axis=1).reshape(nb, 6) - g_base[:, None]) / steps
        p, r = self.decode(X, tb)
        dp, rr = p - self.p0[tb], r
        G[:, :3] += self.lam * 2.0 * dp * self.span
        G[:, 3:] += self.lam * self.w_rot * 2.0 * rr * self.rot_span
        f = g_base + self.lam * (np.sum(dp * dp, axis=1) + self.w_rot * np.sum(rr * rr, axis=1))
        return f, G, per_c

    def value_only(self, Z: np.ndarray) -> float:
        """Objective with one evaluator call of every in-scope timestep (the baseline's unit)."""
        base_t = np.nonzero(self.mask.any(axis=1))[0]
        c = self._hinge_costs(Z[base_t], base_t).sum() if len(base_t) else 0.0
        return float(c + self.lam * self.fidelity(Z))


def _check_inputs(xi0, keypoints_xyz, grasped, mask, names) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Ts = np.asarray(xi0.T_world_ee)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4) or Ts.shape[0] < 1:
        raise ValueError(f"Shape of xi0.T_world_ee should be (T, 4, 4), got {Ts.shape}.")
    T = Ts.shape[0]
    kp = np.asarray(keypoints_xyz, dtype=np.float64)
    if kp.ndim != 2 or kp.shape[1] != 3:
        raise ValueError(f"Shape of keypoints_xyz should be (K, 3), got {kp.shape}.")
    g = np.asarray(grasped)
    if g.shape != (kp.shape[0],) or g.dtype != bool:
        raise ValueError(f"grasped should be a ({kp.shape[0]},) bool array, got {g.shape} {g.dtype}.")
    m = np.asarray(mask)
    if m.ndim != 2 or m.shape[0] != T or m.dtype != bool:
        raise ValueError(f"mask should be a (T, C) = ({T}, C) bool array, got {m.shape} {m.dtype}.")
    if len(names) != m.shape[1]:
        raise ValueError(f"names has {len(names)} entries but mask has C = {m.shape[1]} columns.")
    return kp, g, m


def optimize(
    xi0: Trajectory,
    keypoints_xyz: np.ndarray,
    grasped: np.ndarray,
    evaluator: BatchEvaluator,
    mask: np.ndarray,
    names: tuple[str, ...],
    config: OptimizeConfig,
    ctx: StageContext | None = None,
    *,
    solver: str = "blockwise",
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
            evaluator call per round (needs scipy's reverse-communication SLSQP core, scipy >= 1.16;
            otherwise it falls back to "joint" and says so). "joint": one SLSQP problem over all
            timesteps' variables, value and batched gradient shared per evaluator call.

    Returns:
        The optimized trajectory (source "optimized") and the trace of every iterate.
    """
    if solver not in ("blockwise", "joint"):
        raise ValueError(f"solver: expected 'blockwise' or 'joint', got {solver!r}")
    ctx = ctx or StageContext()
    kp, g, m = _check_inputs(xi0, keypoints_xyz, grasped, mask, names)
    ctx.check()
    t_start = time.perf_counter()
    prob = _Problem(xi0, kp, g, evaluator, m, config)
    T = prob.T
    Z0 = prob.z0.copy()
    notes: list[str] = []
    outside = np.nonzero(((Z0 < 0.0) | (Z0 > 1.0)).any(axis=1))[0]
    if len(outside):
        notes.append(f"xi0 leaves the workspace box at {len(outside)} timestep(s); clipped to the box")

    # One call at xi0: row 0 of the trace, and which timesteps are violated at all.
    hinge0 = prob._hinge_costs(Z0, np.arange(T))
    free_t = np.nonzero(hinge0.sum(axis=1) > 0.0)[0]
    free_t = free_t[free_t >= 1]
    held = T - len(free_t)

    rec = _Recorder(prob, config, ctx)
    rec.add(Z0, float(hinge0.sum()), hinge0.sum(axis=0))
    if solver == "blockwise" and _slsqp_core is None:
        solver = "joint"
        notes.append("scipy's reverse-communication SLSQP core is missing (scipy < 1.16): solved jointly")
    if not len(free_t):
        Zf, message, success, nit = Z0, "xi0 satisfies every constraint in scope; nothing to do", True, 0
        counts = {"nfev": 0, "njev": 0}
    elif solver == "blockwise":
        Zf, message, success, nit, counts = _solve_blockwise(prob, Z0, free_t, hinge0[0], config, rec, ctx)
    else:
        Zf, message, success, nit, counts = _solve_joint(prob, Z0, free_t, config, rec, ctx)
    if prob.nan_seen:
        bad = ", ".join(names[c] for c in sorted(prob.nan_seen))
        notes.append(f"constraint(s) {bad} returned an error (nan) somewhere; counted as 0 there")
    notes.append(f"{len(free_t)} of {T} timesteps optimized, {held} held at xi0 (satisfied or the grasp)")
    ctx.progress(1.0, f"done: {message}")

    iterates = np.stack(rec.Z)
    p_it, r_it = prob.decode(iterates)
    T_world_ee = prob.poses(Zf)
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
        message="; ".join([message] + notes),
        success=success,
        nit=nit,
        nfev=counts["nfev"],
        njev=counts["njev"],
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


class _Recorder:
    """Collects the trace rows (row 0 = xi0) and reports progress per iteration."""

    def __init__(self, prob: _Problem, config: OptimizeConfig, ctx: StageContext) -> None:
        self.prob, self.config, self.ctx = prob, config, ctx
        self.Z: list[np.ndarray] = []
        self.obj: list[float] = []
        self.per_c: list[np.ndarray] = []
        self.fid: list[float] = []

    def add(self, Z: np.ndarray, constraint_cost: float, per_c: np.ndarray) -> None:
        fid = self.prob.fidelity(Z)
        self.Z.append(Z.copy())
        self.per_c.append(np.asarray(per_c, dtype=np.float64).copy())
        self.fid.append(fid)
        self.obj.append(float(constraint_cost + self.prob.lam * fid))
        k = len(self.Z) - 1
        if k:
            self.ctx.progress(k / max(self.config.maxiter, 1), f"iteration {k}: objective {self.obj[-1]:.3e}")


def _solve_joint(prob, Z0, free_t, config, rec: _Recorder, ctx):
    """One SLSQP problem over every free timestep's variables."""
    cache: dict[str, object] = {"x": None}
    counts = {"nfev": 0, "njev": 0}

    def full(x: np.ndarray) -> np.ndarray:
        Z = Z0.copy()
        Z[free_t] = x.reshape(-1, 6)
        return Z

    def evaluate(x: np.ndarray) -> None:
        if cache["x"] is not None and np.array_equal(cache["x"], x):
            return
        ctx.check()
        Z = full(x)
        f, G, per_c = prob.value_and_grad(Z, free_t)
        cache.update(x=x.copy(), f=f, g=G[free_t].ravel(), per_c=per_c, Z=Z)

    def fun(x: np.ndarray) -> float:
        counts["nfev"] += 1
        evaluate(x)
        return cache["f"]  # type: ignore[return-value]

    def jac(x: np.ndarray) -> np.ndarray:
        counts["njev"] += 1
        evaluate(x)
        return cache["g"]  # type: ignore[return-value]

    def callback(xk: np.ndarray) -> None:
        evaluate(xk)
        per_c = cache["per_c"]
        rec.add(cache["Z"], float(np.sum(per_c)), per_c)  # type: ignore[arg-type]

    x0 = np.clip(Z0[free_t], 0.0, 1.0).ravel()
    res = minimize(
        fun,
        x0,
        jac=jac,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * x0.size,
        callback=callback,
        options={"ftol": config.ftol, "maxiter": config.maxiter},
    )
    Zf = full(res.x)
    if not np.array_equal(rec.Z[-1], Zf):
        evaluate(res.x)
        rec.add(Zf, float(np.sum(cache["per_c"])), cache["per_c"])  # type: ignore[arg-type]
    return Zf, str(res.message), bool(res.success), int(res.nit), counts


_EXIT_MODES = {
    0: "Optimization terminated successfully",
    2: "More equality constraints than independent variables",
    3: "More than 3*n iterations in LSQ subproblem",
    4: "Inequality constraints incompatible",
    5: "Singular matrix E in LSQ subproblem",
    6: "Singular matrix C in LSQ subproblem",
    7: "Rank-deficient equality constraint subproblem HFTI",
    8: "Positive directional derivative for linesearch",
    9: "Iteration limit reached",
}


class _Block:
    """The reverse-communication state of one timestep's 6-variable SLSQP problem (bounds only)."""

    N = 6

    def __init__(self, t: int, x0: np.ndarray, config: OptimizeConfig) -> None:
        n = self.N
        self.t = t
        self.x = np.clip(np.asarray(x0, dtype=np.float64), 0.0, 1.0).copy()
        acc = float(config.ftol)
        # Mirrors the set-up of scipy.optimize._slsqp_py._minimize_slsqp for m = 0 constraints.
        self.state = {
            "acc": acc, "alpha": 0.0, "f0": 0.0, "gs": 0.0, "h1": 0.0, "h2": 0.0, "h3": 0.0,
            "h4": 0.0, "t": 0.0, "t0": 0.0, "tol": 10.0 * acc, "exact": 0, "inconsistent": 0,
            "reset": 0, "iter": 0, "itermax": int(config.maxiter), "line": 0, "m": 0, "meq": 0,
            "mode": 0, "n": n,
        }
        self.indices = np.zeros(2 * n + 2, dtype=np.int32)
        size = n * (n + 1) // 2 + 8 * n * n + 35 * n + 28 + 2 * n * (n + 1)
        self.buffer = np.zeros(size, dtype=np.float64)
        self.mult = np.zeros(2 * n + 2, dtype=np.float64)
        self.C = np.zeros((1, n), dtype=np.float64, order="F")
        self.d = np.zeros(1, dtype=np.float64)
        self.xl, self.xu = np.zeros(n), np.ones(n)
        self.f = self.cost = 0.0
        self.g = np.zeros(n)
        self.per_c: np.ndarray | None = None
        self.eval_x: np.ndarray | None = None
        self.iter_prev = 0
        self.done = False
        self.nfev = self.njev = 0
        # the last accepted iterate: x, its constraint cost and per-constraint costs
        self.acc_x = self.x.copy()
        self.acc_cost = 0.0
        self.acc_per_c: np.ndarray | None = None

    def set_eval(self, f: float, g: np.ndarray, cost: float, per_c: np.ndarray) -> None:
        self.f, self.g, self.cost, self.per_c = f, g, cost, per_c
        self.eval_x = self.x.copy()

    def advance(self) -> bool:
        """Run SLSQP until it needs an objective at a new point (True) or has finished (False)."""
        while True:
            _slsqp_core(self.state, self.f, self.g, self.C, self.d, self.x, self.mult, self.xl, self.xu,
                        self.buffer, self.indices)
            np.clip(self.x, 0.0, 1.0, out=self.x)  # SLSQP may overshoot a bound by an ulp
            mode = self.state["mode"]
            if self.state["iter"] > self.iter_prev:
                self.iter_prev = self.state["iter"]
                if self.eval_x is not None and np.array_equal(self.eval_x, self.x):
                    self.acc_x, self.acc_cost, self.acc_per_c = self.x.copy(), self.cost, self.per_c
            if mode == 1:
                self.nfev += 1
                return True
            if mode == -1:
                self.njev += 1
                if self.eval_x is not None and np.array_equal(self.eval_x, self.x):
                    continue  # the gradient came with the value: no new evaluation
                return True
            self.done = True
            if self.eval_x is not None and np.array_equal(self.eval_x, self.x):
                self.acc_x, self.acc_cost, self.acc_per_c = self.x.copy(), self.cost, self.per_c
            return False


def _solve_blockwise(prob, Z0, free_t, hinge_grasp_frame, config, rec: _Recorder, ctx):
    """Independent per-timestep SLSQP problems, advanced in lockstep, one evaluator call per round."""
    blocks = [_Block(int(t), Z0[t], config) for t in free_t]
    const_per_c = hinge_grasp_frame.copy()  # frame 0 is held; its constraint cost is a constant

    def evaluate(batch: list[_Block]) -> None:
        ctx.check()
        X = np.stack([b.x for b in batch])
        tb = np.array([b.t for b in batch])
        f, G, per_c = prob.blocks_value_and_grad(X, tb)
        for i, b in enumerate(batch):
            b.set_eval(float(f[i]), G[i], float(per_c[i].sum()), per_c[i])

    evaluate(blocks)
    for b in blocks:
        b.acc_cost, b.acc_per_c = b.cost, b.per_c
    rounds = 0
    last_iters = 0
    active = list(blocks)
    while active:
        pending = [b for b in active if b.advance()]
        iters = sum(b.iter_prev for b in blocks)
        if iters > last_iters:
            last_iters = iters
            Z = Z0.copy()
            per_c = const_per_c.copy()
            for b in blocks:
                Z[b.t] = b.acc_x
                per_c += b.acc_per_c
            rec.add(Z, float(per_c.sum()), per_c)
        if not pending:
            break
        evaluate(pending)
        rounds += 1
        active = [b for b in active if not b.done]

    Zf = Z0.copy()
    per_c = const_per_c.copy()
    for b in blocks:
        # the solver's final x is its last accepted iterate (or x0 when it never moved)
        Zf[b.t] = b.acc_x
        per_c += b.acc_per_c
    if not np.array_equal(rec.Z[-1], Zf):
        rec.add(Zf, float(per_c.sum()), per_c)
    modes = {}
    for b in blocks:
        modes.setdefault(b.state["mode"], []).append(b.t)
    success = set(modes) == {0}
    if success:
        message = _EXIT_MODES[0]
    else:
        message = "; ".join(
            f"{_EXIT_MODES.get(mode, f'exit mode {mode}')} at {len(ts)} timestep(s)" for mode, ts in sorted(modes.items())
        )
    nit = len(rec.Z) - 1
    counts = {"nfev": rounds + 1, "njev": rounds + 1}
    return Zf, message, success, nit, counts


def heuristic_trajectory(grasp: Grasp, T: int, lift: float = 0.10) -> Trajectory:
    """The constraints-only ablation's xi0 (no video): start at the grasp, lift straight up, hold.

    The lift takes the first half of the trajectory with a smooth (cosine) profile; the orientation
    stays the grasp's.
    """
    if T < 1:
        raise ValueError(f"T must be >= 1, got {T}.")
    Tg = np.asarray(grasp.T_world_grasp, dtype=np.float64)
    if Tg.shape != (4, 4):
        raise ValueError(f"Shape of grasp.T_world_grasp should be (4, 4), got {Tg.shape}.")
    s = np.clip(np.arange(T) / max((T - 1) / 2.0, 1e-9), 0.0, 1.0)
    height = lift * 0.5 * (1.0 - np.cos(np.pi * s))
    T_world_obj = np.repeat(np.eye(4)[None], T, axis=0)
    T_world_obj[:, 2, 3] = height
    return Trajectory(
        T_world_ee=T_world_obj @ Tg,
        T_world_obj=T_world_obj,
        fit_residual=np.zeros(T),
        source="heuristic",
    )


def __getattr__(name: str):
    """The benchmark lives in `emboalign_viz.bench.optimize`; its names stay importable from here."""
    from emboalign_viz.bench import optimize as optimize_bench
    try:
        return getattr(optimize_bench, name)
    except AttributeError:
        raise AttributeError(f"module 'pipeline.optimize.solver' has no attribute {name!r}") from None
