"""The constraints-only ablation's start: a trajectory from the grasp alone, without a video."""

from __future__ import annotations

import numpy as np

from pipeline.core.types import Grasp, Trajectory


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
