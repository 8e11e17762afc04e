"""The execute stage's backend Protocol, and how a verdict reads: judged or not, in one word."""

from __future__ import annotations

from typing import Protocol

from pipeline.core.types import Execution, Grasp, Trajectory, Verdict


class Executor(Protocol):
    """Runs the gripper poses of a trajectory holding the grasp's object; the verdict judges the trial."""

    name: str

    def execute(self, trajectory: Trajectory, grasp: Grasp) -> Execution:
        """The execution, with its verdict and the source that judged it."""
        ...


def is_judged(verdict: Verdict) -> bool:
    """Whether the verdict judges the task (a tabletop check, a person); a plan-only verdict, or a dispatch
    with no success check, does not, and is never stored as the trial's outcome."""
    return bool(verdict.details.get("judged", True))


def verdict_word(verdict: Verdict) -> str:
    """SUCCESS / FAILURE for a judged verdict; PLAN OK / PLAN REFUSED for a plan-only one; else NOT JUDGED."""
    if is_judged(verdict):
        return "SUCCESS" if verdict.success else "FAILURE"
    if verdict.source == "plan-only":
        return "PLAN OK" if verdict.details.get("plan_ok") else "PLAN REFUSED"
    return "NOT JUDGED"
