"""What the embedded-world benchmarks share: the configuration of one benchmark trial."""

from __future__ import annotations

from dataclasses import replace

from pipeline.core.config import PipelineConfig


def trial_config(task: str, seed: int, n_rollouts: int | None = None, n_frames: int | None = None) -> PipelineConfig:
    """The default pipeline on `task`/`seed` with every rollout lifted (the defect statistics need all of them);
    N and T changed only when given."""
    cfg = replace(PipelineConfig(task=task, seed=seed), lift_all=True)
    if n_rollouts is not None:
        cfg = replace(cfg, n_rollouts=n_rollouts)
    if n_frames is not None:
        cfg = replace(cfg, n_frames=n_frames)
    return cfg
