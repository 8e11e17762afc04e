"""The selection stage (paper Eq. 5): rank by s_vis, lift one by one, accept the first with cost <= eps.

- `eq5.py`: the stage function `select(plausibility, lift_and_cost, eps, ...)`; every rollout gets a
  decision whose reason says why it was accepted, rejected or never lifted.
- `spatial.py`: Eq. 4, the program's cost on lifted rollouts (`rollout_costs`), and `grasped_mask`.

The method has no backend to choose; `BACKENDS` maps the name its results are recorded with to where
it lives ("module:function").
"""

from pipeline.selection.eq5 import LiftAndCost, describe_cost, rollout_end_effector, select
from pipeline.selection.spatial import grasped_mask, rollout_costs

BACKENDS: dict[str, str] = {"eq5-sequential": "pipeline.selection.eq5:select"}

__all__ = ["BACKENDS", "LiftAndCost", "describe_cost", "grasped_mask", "rollout_costs", "rollout_end_effector", "select"]
