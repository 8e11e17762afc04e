"""The execute stage: run the final trajectory and judge it (paper Sec. IV-A, the success check).

- `base.py`: the `Executor` Protocol (`execute(trajectory, grasp) -> Execution`).
- `embedded.py`: `TabletopExecutor`, the trajectory run kinematically on the simulated tabletop (the
  embedded backend, "kinematic-sim").
- `plan_only.py`: `execute_imported`, an imported scene's execute stage: plan + pre-flight on the Nova 2
  model ("plan-only"), and with a simulated controller the plan streamed to it ("simulated-controller").
  Neither judges the task (`is_judged`, `verdict_word` in `base.py`).
- `controller.py`: `execution_from_dispatch`, a dispatch to the simulated or the real Nova 2 controller
  judged from the joint stream it executed. It needs the robot model (pinocchio), so like every real
  adapter it is named in `BACKENDS` and imported from its module, not loaded with this package.
"""

from pipeline.execute.base import Executor, is_judged, verdict_word
from pipeline.execute.embedded import TabletopExecutor

BACKENDS: dict[str, str] = {
    "kinematic-sim": "pipeline.execute.embedded:TabletopExecutor",
    "controller": "pipeline.execute.controller:execution_from_dispatch",
    "plan-only": "pipeline.execute.plan_only:execute_imported",
}

__all__ = ["BACKENDS", "Executor", "TabletopExecutor", "is_judged", "verdict_word"]
