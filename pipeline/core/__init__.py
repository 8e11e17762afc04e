"""What every stage shares: the data passed between stages, the parameters, the stage context.

- `types.py`: the frozen dataclasses that flow between stages (`Observation` -> ... -> `Execution`)
  and the stage list `STAGES`.
- `config.py`: `PipelineConfig` and `OptimizeConfig`, every tunable with its default in one place.
- `context.py`: `StageContext` (progress and cancellation), passed to every stage as `ctx`.
- `geometry.py`: poses, rotations and the one place quaternion orders are converted.
- `video.py`: mp4 encoding and decoding of rollout frames.
- `model_io.py`: loading real models' weights and running external model commands.
- `native.py`: native libraries the wheels expect from the system.

This package re-exports the names of the first three, which are cheap to import (numpy only).
"""

from pipeline.core.config import TASKS, OptimizeConfig, PipelineConfig
from pipeline.core.context import Cancelled, StageContext
from pipeline.core.types import (
    STAGE_TITLES,
    STAGES,
    Camera,
    ConstraintProgram,
    ConstraintSpec,
    Decision,
    DepthFit,
    Diagnostics,
    Execution,
    Grasp,
    Keypoints,
    Lifted,
    Observation,
    OptimizeResult,
    OptTrace,
    Plausibility,
    Rollout,
    RolloutCost,
    RolloutSet,
    Scores,
    Selection,
    SelectionResult,
    Track2D,
    Track3D,
    Tracks,
    Trajectory,
    Verdict,
    Violation,
)

__all__ = [
    "STAGES",
    "STAGE_TITLES",
    "TASKS",
    "Camera",
    "Cancelled",
    "ConstraintProgram",
    "ConstraintSpec",
    "Decision",
    "DepthFit",
    "Diagnostics",
    "Execution",
    "Grasp",
    "Keypoints",
    "Lifted",
    "Observation",
    "OptTrace",
    "OptimizeConfig",
    "OptimizeResult",
    "PipelineConfig",
    "Plausibility",
    "Rollout",
    "RolloutCost",
    "RolloutSet",
    "Scores",
    "Selection",
    "SelectionResult",
    "StageContext",
    "Track2D",
    "Track3D",
    "Tracks",
    "Trajectory",
    "Verdict",
    "Violation",
]
