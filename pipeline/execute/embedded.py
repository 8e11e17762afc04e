"""The embedded executor: the final trajectory run kinematically on the simulated tabletop and judged.

The grasped object moves rigidly with the gripper once it holds; the task's success check reads only the
world state the execution leaves (`pipeline.sim.execute`, thresholds in docs/tasks.md).
"""

from __future__ import annotations

from pipeline.core.types import Execution, Grasp, Trajectory
from pipeline.sim import WorldSpec, execute


class TabletopExecutor:
    """Executes trajectories in the tabletop world the trial observed."""

    name = "kinematic-sim"

    def __init__(self, world: WorldSpec) -> None:
        self.world = world

    def execute(self, trajectory: Trajectory, grasp: Grasp) -> Execution:
        """Run the gripper poses of `trajectory` holding `grasp`'s object; the verdict judges the trial."""
        verdict, record = execute(self.world, trajectory.T_world_ee, grasp.T_world_grasp, grasp.object_name)
        return Execution(verdict=verdict, trajectory_source=trajectory.source, record=record)
