"""A Trial whose stages return the small synthetic outputs of tests/store/synthetic.py.

The app is tested against the real stage graph (fingerprints, reuse, stale, records) without waiting
for the simulator: only the stage bodies are replaced. `slow_stage` makes one stage wait on its
context so that tests can see it running and cancel it.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from pipeline.core import types as t
from pipeline.core.config import PipelineConfig
from pipeline.graph.trial import Trial
from tests.store import synthetic as S

N = 3


def _selection() -> t.SelectionResult:
    return t.SelectionResult(selection=S.selection(), costs=(S.rollout_cost(0), S.rollout_cost(2)))


class SyntheticTrial(Trial):
    """Every stage returns synthetic data; `slow_stage` waits until `release` is set (or cancel)."""

    def __init__(self, config: PipelineConfig | None = None, *, slow_stage: str | None = None,
                 fail_stage: str | None = None) -> None:
        super().__init__(config or PipelineConfig(n_rollouts=N, n_frames=S.T_FRAMES))
        self.slow_stage = slow_stage
        self.fail_stage = fail_stage
        self.release = threading.Event()
        self.started = threading.Event()

    def _body(self, stage: str, ctx, output, backend: str, note: str = ""):
        if stage == self.fail_stage:
            raise RuntimeError(f"synthetic failure in {stage}")
        if stage == self.slow_stage:
            self.started.set()
            for i in range(1000):
                ctx.check()
                ctx.progress(i / 1000, f"{stage}: step {i}")
                if self.release.wait(0.01):
                    break
        return output, backend, note

    def _stage_observation(self, ctx):
        return self._body("observation", ctx, S.observation(), "embedded:sim-tabletop", "synthetic")

    def _stage_keypoints(self, ctx):
        return self._body("keypoints", ctx, S.keypoints(), "embedded:sim-masks", "4 keypoints")

    def _stage_constraints(self, ctx):
        prog = S.program()
        self.programs.append(prog)
        return self._body("constraints", ctx, prog, prog.backend, "1 constraint")

    def _stage_rollouts(self, ctx):
        return self._body("rollouts", ctx, S.rollout_set(N), "embedded:sim-rollouts", f"{N} rollouts")

    def _stage_plausibility(self, ctx):
        scores = t.Scores(plausibility=S.plausibility(N), diagnostics=tuple(S.diagnostics(i) for i in range(N)))
        return self._body("plausibility", ctx, scores, "embedded:latent-world-model@000000000000")

    def _stage_tracking(self, ctx):
        return self._body("tracking", ctx, t.Tracks(tracks=(S.track2d(0), S.track2d(2))), "embedded:lk")

    def _stage_depth(self, ctx):
        return self._body("depth", ctx, t.Lifted(tracks=(S.track3d(0), S.track3d(2))),
                          "embedded:affine-corrupted-sim-depth")

    def _stage_selection(self, ctx):
        return self._body("selection", ctx, _selection(), "eq5-sequential", "accepted 2")

    def _stage_grasp(self, ctx):
        return self._body("grasp", ctx, S.grasp(), "embedded:antipodal")

    def _stage_retarget(self, ctx):
        return self._body("retarget", ctx, S.trajectory(), "kabsch")

    def _stage_optimize(self, ctx):
        res = t.OptimizeResult(trajectory=S.trajectory("optimized", 0.01), trace=S.opt_trace())
        return self._body("optimize", ctx, res, "slsqp")

    def _stage_execute(self, ctx):
        ex = t.Execution(verdict=S.verdict(), trajectory_source="optimized", record={"steps": np.arange(3)})
        return self._body("execute", ctx, ex, "kinematic-sim", "on top")


def wait_for(predicate, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def open_page(ctx, url: str):
    """A new page of a Playwright browser context at `url`, once the app's GUI has loaded."""
    page = ctx.new_page()
    page.goto(url)
    page.get_by_role("button", name="Next step").first.wait_for(timeout=20_000)
    return page


def type_into(page, label: str, text: str) -> None:
    """Fill the visible input or textarea of the GUI element labelled `label`, then leave it (viser sends on blur).

    viser's <label for=...> does not point at its input's id, so the input beside the label is found.
    """
    box = page.locator(f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class, 'mantine-Flex-root')]"
                       "[1]//*[self::input or self::textarea]").filter(visible=True).first
    box.wait_for(timeout=5_000)
    box.fill(text)
    box.evaluate("e => e.blur()")
