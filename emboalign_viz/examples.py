"""Worked examples of the paper's five failure modes on the embedded tabletop, one click away in the app.

Each example is a task, a seed and the settings changed from the defaults (named beside it), found
by running the default pipeline over evaluation seeds and reading why each failed trial failed. The
app's "Sessions" folder opens one as a new session (`emboalign-viz demo --example MODE` from the
command line); `docs/tasks.md` lists the same table (`markdown_table`), and
`tests/cli/test_examples.py` runs each one and checks that it shows its failure mode.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from emboalign_viz.store.annotations import FAILURE_MODE_LABELS, FAILURE_MODES
from pipeline.core.config import PipelineConfig


@dataclass(frozen=True)
class FailureExample:
    """One trial that fails in one of the paper's failure modes, and what the user sees there."""

    mode: str  # one of FAILURE_MODES
    task: str
    seed: int
    shows: str  # what to look at, in a sentence
    settings: dict[str, Any] = field(default_factory=dict)  # PipelineConfig fields changed from the default

    @property
    def label(self) -> str:
        """How the app lists it: the mode, then the trial and any changed setting."""
        changed = "".join(f", {k}={v}" for k, v in self.settings.items())
        return f"{FAILURE_MODE_LABELS[self.mode]}: {self.task} seed {self.seed}{changed}"

    def config(self) -> PipelineConfig:
        """The trial's configuration: the defaults with `settings` applied."""
        cfg = replace(PipelineConfig(task=self.task, seed=self.seed), **self.settings)
        cfg.validate()
        return cfg


EXAMPLES: tuple[FailureExample, ...] = ()


def example(mode: str) -> FailureExample:
    """The example of a failure mode (its id, e.g. "depth-estimation", or its label); a clear error otherwise."""
    for ex in EXAMPLES:
        if mode in (ex.mode, FAILURE_MODE_LABELS[ex.mode]):
            return ex
    known = ", ".join(ex.mode for ex in EXAMPLES) or "none"
    raise ValueError(f"--example: no example of failure mode {mode!r}; expected one of: {known}")


def markdown_table() -> str:
    """The examples as the Markdown table of docs/tasks.md."""
    lines = ["| failure mode | task | seed | changed setting | what it shows |", "|---|---|---|---|---|"]
    for ex in EXAMPLES:
        changed = ", ".join(f"`{k}={v}`" for k, v in ex.settings.items()) or "none"
        lines.append(f"| {FAILURE_MODE_LABELS[ex.mode]} | {ex.task} | {ex.seed} | {changed} | {ex.shows} |")
    return "\n".join(lines)


__all__ = ["EXAMPLES", "FAILURE_MODES", "FailureExample", "example", "markdown_table"]
