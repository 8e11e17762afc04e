"""The sandbox's value types: its limits, the results of an evaluation, handles on resident inputs.

Host side only (the worker never imports this module).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.constraints.parse import ProgramLimits


@dataclass(frozen=True)
class SandboxConfig:
    """Limits of the sandbox worker.

    Time: a constraint may run `time_limit_s + row_time_s * B` on a batch of B rows (the worker's timer
    stops it and goes on; the parent kills a worker that does not answer `kill_grace_s` later); one
    evaluation (every constraint of a program on one batch) may run `eval_budget_s + row_time_s * B`,
    at most `max_eval_budget_s`, after which every constraint not yet run is cut off at once.

    The two `test_only_*` fields exist for the tests that prove each sandbox layer on its own; no
    caller outside tests/ sets them, and their defaults are every layer on.
    """

    time_limit_s: float = 0.5  # per constraint on a small batch; also the module-level code's deadline
    row_time_s: float = 5e-5  # added per batch row, to the per-constraint limit and to the budget
    eval_budget_s: float = 2.0  # per evaluation (all constraints, one batch), before the row term
    max_eval_budget_s: float = 20.0  # whatever the batch size
    kill_grace_s: float = 0.5  # how long past the worker's own timer the parent waits before killing it
    memory_mb: int = 512  # address space the program may add on top of the worker's baseline
    max_recursion: int = 400  # Python frames
    start_timeout_s: float = 30.0  # how long a (re)started worker may take to come up
    verify_rows: int = 4  # rows on which a batched function is checked against the scalar one
    max_programs: int = 32  # compiled program versions cached in the worker
    max_resident_mb: int = 64  # resident inputs (`put_inputs`) the worker keeps, least recently used out
    worker_stderr: bool = False  # pass the worker's stderr through (debugging)
    max_reply_header_kb: int = 64  # a reply's JSON header (messages in it are capped far below this)
    program_limits: ProgramLimits = field(default_factory=ProgramLimits)  # constraints and characters per program
    # Test-only: never set outside tests/. True skips the AST whitelist (the program runs as written);
    # a tuple names the OS layers to install (None: all of them, see `layers.LAYERS`).
    test_only_skip_ast_check: bool = False
    test_only_os_layers: tuple[str, ...] | None = None

    def per_constraint_s(self, rows: int) -> float:
        """A constraint's time on a batch of `rows` rows."""
        return min(self.time_limit_s + self.row_time_s * rows, self.budget_s(rows))

    def budget_s(self, rows: int) -> float:
        """One evaluation's total time on a batch of `rows` rows."""
        return min(self.eval_budget_s + self.row_time_s * rows, self.max_eval_budget_s)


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
