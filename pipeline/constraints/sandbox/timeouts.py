"""Time on the host side: one evaluation's deadlines, and the time-outs remembered between calls.

Host side. `EvalRun` carries an evaluation's per-constraint deadline and its total budget (see
`SandboxConfig.per_constraint_s` / `budget_s`); `TimeoutMemory` keeps what timed out (or failed at
module level) so that an optimizer calling the same program a hundred times does not pay the
deadline a hundred times, but only per program version and batch size: an edit, a new version or a
different batch tries again, and the memory is bounded.
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict

import numpy as np

from pipeline.constraints.sandbox.compiled import CompiledProgram
from pipeline.constraints.sandbox.records import ResidentInputs


class TimeoutMemory:
    """(source key, program version, rows) x constraint name -> the error of an earlier time-out; LRU-bounded."""

    def __init__(self, capacity: int = 1024):
        self.capacity = capacity
        self._items: OrderedDict[tuple, str] = OrderedDict()

    def get(self, version: tuple, name: str) -> str | None:
        """The remembered error, or None."""
        hit = self._items.get((version, name))
        if hit is not None:
            self._items.move_to_end((version, name))
        return hit

    def put(self, version: tuple, name: str, error: str) -> None:
        """Remember `error` for `name` under `version`."""
        self._items[(version, name)] = error
        self._items.move_to_end((version, name))
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)

    def __len__(self) -> int:
        return len(self._items)


@dataclasses.dataclass
class EvalRun:
    """One evaluation in progress: its inputs, where its results go, and its time."""

    comp: CompiledProgram
    version: tuple  # (source key, program version, rows): what a remembered time-out is keyed by
    ee: np.ndarray
    kps: np.ndarray
    grasped: np.ndarray
    inputs: ResidentInputs | None
    values: np.ndarray
    col: dict
    errors: dict
    vec: dict
    per_s: float
    budget_s: float
    t_end: float = 0.0

    def __post_init__(self):
        self.t_end = time.monotonic() + self.budget_s
