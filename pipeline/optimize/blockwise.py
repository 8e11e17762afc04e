"""The blockwise strategy: Eq. 6 as one 6-variable SLSQP problem per timestep, all in lockstep.

The objective is a sum of per-timestep terms f_t(xi_t) with no coupling between timesteps, so
solving every timestep's block on its own solves Eq. 6 exactly. The blocks advance together
through SciPy's reverse-communication SLSQP core (`slsqp_core.Block`): each round, every block that
needs a new point contributes 1 + 6 configurations (value and forward finite differences) to ONE
batched evaluator call; the fidelity gradient is analytic, and a gradient request at an already
evaluated point costs nothing.
"""

from __future__ import annotations

import numpy as np

from pipeline.core.config import OptimizeConfig
from pipeline.core.context import StageContext
from pipeline.optimize.problem import Problem
from pipeline.optimize.record import Recorder, SolveResult
from pipeline.optimize.slsqp_core import EXIT_MODES, Block


def solve_blockwise(
    prob: Problem,
    Z0: np.ndarray,
    free_t: np.ndarray,
    hinge_grasp_frame: np.ndarray,
    config: OptimizeConfig,
    rec: Recorder,
    ctx: StageContext,
) -> SolveResult:
    """Minimise each free timestep's block from Z0 (T,6), one evaluator call per round.

    hinge_grasp_frame (C,) is the constraint cost of the held frame 0, a constant of every iterate.
    A trace row is recorded whenever any block has accepted a new iterate.
    """
    blocks = [Block(int(t), Z0[t], config.ftol, config.maxiter) for t in free_t]
    const_per_c = hinge_grasp_frame.copy()

    def evaluate(batch: list[Block]) -> None:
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
    modes: dict[int, list[int]] = {}
    for b in blocks:
        modes.setdefault(b.state["mode"], []).append(b.t)
    success = set(modes) == {0}
    if success:
        message = EXIT_MODES[0]
    else:
        message = "; ".join(
            f"{EXIT_MODES.get(mode, f'exit mode {mode}')} at {len(ts)} timestep(s)"
            for mode, ts in sorted(modes.items())
        )
    return SolveResult(Zf, message, success, len(rec.Z) - 1, rounds + 1, rounds + 1)
