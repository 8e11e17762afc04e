"""Reviewing stored trials: why a decision was made and what would change it (`explain`), what went
wrong (`triage`), and what changed between two runs (`diff`). Everything is computed from the stored
stage outputs; nothing here re-runs a stage or reads the simulator's private truth."""

from emboalign_viz.review.explain import Action, Explanation, OptimizerWhy, RolloutWhy, explain, optimizer_why
from emboalign_viz.review.stored import StoredTrial, load_stored

__all__ = ["Action", "Explanation", "OptimizerWhy", "RolloutWhy", "StoredTrial", "explain", "load_stored",
           "optimizer_why"]
