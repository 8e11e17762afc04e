"""The execute stage's backend Protocol: something that runs the final trajectory and judges it."""

from __future__ import annotations

from typing import Protocol

from pipeline.core.types import Execution, Grasp, Trajectory


class Executor(Protocol):
    """Runs the gripper poses of a trajectory holding the grasp's object; the verdict judges the trial."""

    name: str

    def execute(self, trajectory: Trajectory, grasp: Grasp) -> Execution:
        """The execution, with its verdict and the source that judged it."""
        ...
