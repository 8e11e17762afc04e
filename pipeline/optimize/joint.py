"""The joint strategy: one SLSQP problem (SciPy's public `minimize`) over every free timestep's variables.

Value and batched finite-difference gradient come from one evaluator call per new point and are
shared by `fun` and `jac`. It needs nothing private from SciPy, so it is also the fallback when the
private SLSQP core the blockwise strategy drives does not match the installed SciPy.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from pipeline.core.config import OptimizeConfig
from pipeline.core.context import StageContext
from pipeline.optimize.problem import Problem
from pipeline.optimize.record import Recorder, SolveResult


def solve_joint(
    prob: Problem, Z0: np.ndarray, free_t: np.ndarray, config: OptimizeConfig, rec: Recorder, ctx: StageContext
) -> SolveResult:
    """Minimise Eq. 6 over the variables of timesteps free_t from Z0 (T,6); every iterate goes to rec."""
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
    return SolveResult(Zf, str(res.message), bool(res.success), int(res.nit), counts["nfev"], counts["njev"])
