"""Measuring the selection stage against the simulator's defect labels (evaluation-only data).

The labels come from the embedded world's private data (`eval_only/`); the pipeline's stages never
read them, so these rows live with the benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.graph import Trial


@dataclass(frozen=True)
class RolloutRow:
    """One rollout's fate against its (evaluation-only) defect label."""

    rollout: int
    label: str  # "clean" or the defect type
    s_vis: float
    rank: int
    cost: float | None
    status: str
    criterion: str  # "accepted" | "constraint:<name>" | "diagnostic" | "ranked-below" | "passes"


def rollout_rows(trial: Trial, labels: tuple[str, ...]) -> list[RolloutRow]:
    """Per-rollout rows for the defect statistics (needs the trial lifted with lift_all)."""
    sel = trial.outputs["selection"]
    rows = []
    for d in sel.selection.decisions:
        cost = sel.cost(d.rollout)
        if d.status == "accepted":
            crit = "accepted"
        elif cost is not None and cost.total > sel.selection.eps:
            worst = max(cost.per_constraint.items(), key=lambda kv: kv[1])[0] if cost.per_constraint else "?"
            crit = f"constraint:{worst}"
        elif "diagnostic" in d.reason:
            crit = "diagnostic"
        else:
            crit = "ranked-below"
        rows.append(RolloutRow(d.rollout, labels[d.rollout], float(d.s_vis), d.rank,
                               None if cost is None else float(cost.total), d.status, crit))
    return rows


def roc_auc(scores_pos: list[float], scores_neg: list[float]) -> float | None:
    """P(score of a positive > score of a negative), ties counted half (Mann-Whitney)."""
    if not scores_pos or not scores_neg:
        return None
    pos = np.asarray(scores_pos)[:, None]
    neg = np.asarray(scores_neg)[None, :]
    return float(((pos > neg).sum() + 0.5 * (pos == neg).sum()) / (pos.size * neg.size))
