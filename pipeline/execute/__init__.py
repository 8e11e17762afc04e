"""The execute stage: run the final trajectory and judge it (paper Sec. IV-A, the success check).

- `base.py`: the `Executor` Protocol (`execute(trajectory, grasp) -> Execution`).
- `embedded.py`: `TabletopExecutor`, the trajectory run kinematically on the simulated tabletop (the
  embedded backend, "kinematic-sim").
- `controller.py`: `execution_from_dispatch`, a dispatch to the simulated or the real Nova 2 controller
  judged from the joint stream it executed. It needs the robot model (pinocchio), so like every real
  adapter it is named in `BACKENDS` and imported from its module, not loaded with this package.
"""

from pipeline.execute.base import Executor
from pipeline.execute.embedded import TabletopExecutor

BACKENDS: dict[str, str] = {
    "kinematic-sim": "pipeline.execute.embedded:TabletopExecutor",
    "controller": "pipeline.execute.controller:execution_from_dispatch",
}

__all__ = ["BACKENDS", "Executor", "TabletopExecutor"]
