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

from emboalign_viz.store.annotations import FAILURE_MODE_LABELS
from pipeline.core.config import PipelineConfig


@dataclass(frozen=True)
class FailureExample:
    """One trial that fails in one of the paper's failure modes, and what the user sees there."""

    mode: str  # one of emboalign_viz.store.annotations.FAILURE_MODES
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


EXAMPLES: tuple[FailureExample, ...] = (
    FailureExample(
        "video-generation-quality", "hammer", 205,
        "the first rollout in s_vis order that passes the constraints (11) is an interpenetrating one, a defect of "
        "the video that neither s_vis nor the program catches: executed, the hammer enters the table by 13 mm"),
    FailureExample(
        "vlm-keypoint-referring", "hammer", 2,
        "at half resolution the block has keypoints on its top only, so the program's \"lowest keypoint\" of the "
        "block is 3 cm up: \"the block stays on the table\" fails on every frame of clean rollouts too, even on "
        "their true tracks",
        {"width": 160, "height": 120}),
    FailureExample(
        "retargeting-failure", "stack", 206,
        "a clean rollout (14) is accepted and tracked well (3D median 1.4 mm), but the rigid fit of the small "
        "carried block, half covered by the gripper, tilts it: the executed green block is tilted 50 degrees and "
        "enters the red one by 17 mm"),
    FailureExample(
        "other", "place-securely", 200,
        "nothing is accepted: the tracker loses the carried block, so every clean rollout's end state misses the "
        "target; the Rollouts tab shows each rejection"),
)


def example(mode: str) -> FailureExample:
    """The example of a failure mode (its id, e.g. "retargeting-failure", its name, or the app's label of the
    example); a clear error otherwise."""
    for ex in EXAMPLES:
        if mode in (ex.mode, FAILURE_MODE_LABELS[ex.mode], ex.label):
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


__all__ = ["EXAMPLES", "FailureExample", "example", "markdown_table"]
