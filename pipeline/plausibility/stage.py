"""The plausibility stage: s_vis of every rollout (Eq. 3) and the per-rollout diagnostics."""

from __future__ import annotations

from pipeline.core.context import StageContext
from pipeline.core.types import Observation, RolloutSet, Scores
from pipeline.plausibility.diagnostics import diagnose
from pipeline.plausibility.eq3 import PlausibilityBackend


def score_rollouts(
    rollouts: RolloutSet, observation: Observation, backend: PlausibilityBackend, ctx: StageContext
) -> Scores:
    """Eq. 3 for every rollout with `backend`, then each rollout's first-frame and camera-motion diagnostics."""
    plausibility = backend.score(rollouts, ctx.sub(0, 0.6))
    diagnostics = []
    for i, rollout in enumerate(rollouts.rollouts):
        ctx.check()
        diagnostics.append(diagnose(rollout, observation))
        ctx.progress(0.6 + 0.4 * (i + 1) / rollouts.count, f"diagnostics {i + 1}/{rollouts.count}")
    return Scores(plausibility=plausibility, diagnostics=tuple(diagnostics))
