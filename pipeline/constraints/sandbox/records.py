"""The sandbox's value types: its limits, the results of an evaluation, handles on resident inputs.

Host side only (the worker never imports this module).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SandboxConfig:
    """Limits of the sandbox worker."""

    time_limit_s: float = 0.5  # deadline per batch (one round trip); overrun kills the worker
    memory_mb: int = 512  # address space the program may add on top of the worker's baseline
    max_recursion: int = 400  # Python frames
    start_timeout_s: float = 30.0  # how long a (re)started worker may take to come up
    verify_rows: int = 4  # rows on which a batched function is checked against the scalar one
    max_programs: int = 32  # compiled program versions cached in the worker
    max_resident_mb: int = 64  # resident inputs (`put_inputs`) the worker keeps, least recently used out
    worker_stderr: bool = False  # pass the worker's stderr through (debugging)


@dataclass(frozen=True)
class EvalResult:
    """Constraint values of one batch."""

    values: np.ndarray  # (B, C) float64; nan where the constraint failed for that row
    errors: dict[str, str]  # constraint name -> message (compile, run-time, time-out)
    vectorized: bool  # every evaluated constraint ran in its batched form
    names: tuple[str, ...] = ()  # (C,) column names, the program's constraints in order
    per_constraint_vectorized: dict[str, bool] | None = None


@dataclass(frozen=True, eq=False)
class ResidentInputs:
    """A handle on inputs uploaded once with `Sandbox.put_inputs` (read-only copies kept here).

    `rollouts` and `timesteps` are set when the inputs were given as (N, T, ...) rollouts.
    """

    key: str  # a label (yours, or made up); the wire id below is unique per handle
    ee: np.ndarray  # (B, 3) float64, read-only
    keypoints: np.ndarray  # (B, K, 3) float64, read-only
    rollouts: int | None = None
    timesteps: int | None = None
    wire_id: str = ""

    @property
    def rows(self) -> int:
        """B, the number of rows."""
        return int(self.ee.shape[0])

    @property
    def num_keypoints(self) -> int:
        """K."""
        return int(self.keypoints.shape[1])

    @property
    def nbytes(self) -> int:
        """Bytes of both arrays (what the worker keeps)."""
        return int(self.ee.nbytes + self.keypoints.nbytes)


@dataclass(frozen=True)
class Rescore:
    """`Sandbox.rescore`: the raw evaluation and Eq. 2 of every rollout."""

    result: EvalResult  # values (N*T, C)
    costs: list  # list[RolloutCost], one per rollout
    mask: np.ndarray  # (T, C) scope mask used
