"""`Sandbox.evaluator`: a program and a grasp mask bound into a callable over batches (host side)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from pipeline.constraints.sandbox.records import EvalResult
from pipeline.core.types import ConstraintProgram


class Evaluates(Protocol):
    """What a `BatchEvaluator` needs of its sandbox (`host.Sandbox`)."""

    def evaluate(self, program: ConstraintProgram, ee: np.ndarray, keypoints: np.ndarray,
                 grasped: np.ndarray) -> EvalResult: ...


class BatchEvaluator:
    """`sandbox.evaluator(program, grasped)`; the last result (with its errors) is kept in `.last`."""

    def __init__(self, sandbox: Evaluates, program: ConstraintProgram, grasped: np.ndarray):
        self.sandbox = sandbox
        self.program = program
        self.grasped = grasped
        self.last: EvalResult | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The program's constraint names: the columns of the values."""
        return self.program.names

    def __call__(self, ee: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        self.last = self.sandbox.evaluate(self.program, ee, keypoints, self.grasped)
        return self.last.values


