"""What a solve strategy hands back: the trace rows it recorded and how it ended."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.config import OptimizeConfig
from pipeline.core.context import StageContext
from pipeline.optimize.problem import Problem


@dataclass(frozen=True)
class SolveResult:
    """How one solve strategy ended: the final (T,6) normalised variables and SciPy's counts."""

    Z: np.ndarray
    message: str
    success: bool
    nit: int
    nfev: int
    njev: int


class Recorder:
    """Collects the trace rows (row 0 = xi0) and reports progress per iteration."""

    def __init__(self, prob: Problem, config: OptimizeConfig, ctx: StageContext) -> None:
        self.prob, self.config, self.ctx = prob, config, ctx
        self.Z: list[np.ndarray] = []
        self.obj: list[float] = []
        self.per_c: list[np.ndarray] = []
        self.fid: list[float] = []

    def add(self, Z: np.ndarray, constraint_cost: float, per_c: np.ndarray) -> None:
        """Record the iterate Z (T,6) with its total and per-constraint (C,) constraint cost."""
        fid = self.prob.fidelity(Z)
        self.Z.append(Z.copy())
        self.per_c.append(np.asarray(per_c, dtype=np.float64).copy())
        self.fid.append(fid)
        self.obj.append(float(constraint_cost + self.prob.lam * fid))
        k = len(self.Z) - 1
        if k:
            self.ctx.progress(k / max(self.config.maxiter, 1), f"iteration {k}: objective {self.obj[-1]:.3e}")
