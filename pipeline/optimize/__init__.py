"""The optimize stage (paper Eq. 6): refine xi0 against the constraint program, every iterate recorded.

`optimize` minimises constraint cost + lambda * distance from xi0 with SLSQP; `heuristic_trajectory`
is the constraints-only ablation's start. The evaluator it takes is a `ConstraintEvaluator` (the
sandbox's `evaluator(program, grasped)` is one). `BACKENDS` maps the stage's backend name, as the
stage graph records it, to where the function that produces its output lives ("module:function",
like every stage package).
"""

from pipeline.core.config import OptimizeConfig
from pipeline.optimize.heuristic import heuristic_trajectory
from pipeline.optimize.problem import ConstraintEvaluator
from pipeline.optimize.solver import METHOD, METHOD_JOINT, optimize

BACKENDS: dict[str, str] = {"slsqp": "pipeline.optimize.solver:optimize"}

__all__ = [
    "BACKENDS",
    "METHOD",
    "METHOD_JOINT",
    "ConstraintEvaluator",
    "OptimizeConfig",
    "heuristic_trajectory",
    "optimize",
]
