"""The embedded simulated tabletop: six tasks, RGB-D rendering, a rollout generator with injected
hallucinations, and kinematic execution with a per-task success check. The embedded VLM that writes this world's
constraint programs is `pipeline.constraints.embedded`.

The tasks, contact models and thresholds are written down in docs/tasks.md.
"""

from pipeline.core.config import TASKS
from pipeline.sim._execute import MAX_PENETRATION_M, SUCCESS_THRESHOLDS, execute
from pipeline.sim._render import observe
from pipeline.sim._rollouts import SimPrivate, clean_videos, generate_rollouts, rendered_depth
from pipeline.sim._world import WorldSpec, make_world

__all__ = [
    "TASKS",
    "WorldSpec",
    "SimPrivate",
    "SUCCESS_THRESHOLDS",
    "MAX_PENETRATION_M",
    "make_world",
    "observe",
    "generate_rollouts",
    "clean_videos",
    "rendered_depth",
    "execute",
]
