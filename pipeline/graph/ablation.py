"""The paper's component ablation ("Video vs. Constraints") on one trial, sharing its work.

Every variant reuses the trial's rollouts, plausibility scores and lifting; only what differs is
computed: constraints-only plans from the observation with the same solver and a heuristic initial
trajectory; video-only executes the retargeted top-s_vis rollout as-is; +selection executes the
retargeted accepted rollout as-is; +opt (the full method) executes the optimized trajectory.

The per-rollout statistics against the simulator's defect labels are the benchmark's
(`emboalign_viz/bench/defects.py`): nothing in the pipeline reads the labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.context import StageContext
from pipeline.graph.trial import Trial
from pipeline.optimize import heuristic_trajectory

VARIANTS: tuple[str, ...] = ("constraints-only", "video-only", "+selection", "+opt")


@dataclass(frozen=True)
class VariantOutcome:
    """How one ablation variant ended on the trial."""

    variant: str
    success: bool
    reason: str
    trajectory_source: str  # "" when nothing was executed
    details: dict


def _failed(variant: str, reason: str) -> VariantOutcome:
    return VariantOutcome(variant=variant, success=False, reason=reason, trajectory_source="", details={})


def _executed(trial: Trial, variant: str, traj, grasp) -> VariantOutcome:
    ex = trial.execute_trajectory(traj, grasp)
    v = ex.verdict
    return VariantOutcome(variant=variant, success=bool(v.success), reason=v.reason,
                          trajectory_source=traj.source, details=dict(v.details))


def run_variants(trial: Trial, ctx: StageContext | None = None) -> dict[str, VariantOutcome]:
    """Run the four variants on a trial (runs the trial's own stages first if needed)."""
    ctx = ctx or StageContext()
    trial.run_all(ctx.sub(0.0, 0.7))
    out: dict[str, VariantOutcome] = {}
    grasp = trial.outputs.get("grasp")
    if grasp is None:
        try:
            grasp = trial.compute_grasp(ctx)[0]
        except Exception as e:  # no grasp means no variant can execute
            for v in VARIANTS:
                out[v] = _failed(v, f"no grasp: {e}")
            return out
    # constraints-only: no video; the same solver from a heuristic start.
    try:
        xi_h = heuristic_trajectory(grasp, trial.config.n_frames)
        opt = trial.optimize_from(xi_h, ctx.sub(0.7, 0.85))
        out["constraints-only"] = _executed(trial, "constraints-only", opt.trajectory, grasp)
    except Exception as e:
        out["constraints-only"] = _failed("constraints-only", f"{type(e).__name__}: {e}")
    # video-only: the most plausible rollout, no filtering, no optimization.
    top = int(np.argmin(trial.outputs["plausibility"].plausibility.s_vis))
    try:
        out["video-only"] = _executed(trial, "video-only", trial.retarget_rollout(top, grasp), grasp)
    except Exception as e:
        out["video-only"] = _failed("video-only", f"{type(e).__name__}: {e}")
    acc = trial.accepted_rollout()
    if acc is None:
        out["+selection"] = _failed("+selection", "no rollout accepted")
        out["+opt"] = _failed("+opt", "no rollout accepted")
        return out
    out["+selection"] = _executed(trial, "+selection", trial.outputs["retarget"], grasp)
    ex = trial.outputs.get("execute")
    if ex is None:
        out["+opt"] = _failed("+opt", f"execute {trial.state('execute')}: {trial.records['execute'].error}")
    else:
        out["+opt"] = VariantOutcome("+opt", bool(ex.verdict.success), ex.verdict.reason,
                                     ex.trajectory_source, dict(ex.verdict.details))
    return out


