"""The failure-mode examples: one per mode of the paper, listed in docs/tasks.md, each really failing that way.

The checks read the embedded world's truth (labels, true tracks), which a test may do: they confirm
that the example shows what its row says, the way a person reading the session would.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from emboalign_viz.app import launch
from emboalign_viz.bench.tracking import rollout_errors, truth_cost
from emboalign_viz.cli.main import main
from emboalign_viz.examples import EXAMPLES, example, markdown_table
from emboalign_viz.store.annotations import FAILURE_MODES
from pipeline.core.config import PipelineConfig
from pipeline.graph import Trial
from pipeline.sim import rendered_depth
from pipeline.sim._truth import keypoint_tracks

ROOT = Path(__file__).resolve().parents[2]


def test_one_example_per_failure_mode_and_docs_list_them():
    modes = [ex.mode for ex in EXAMPLES]
    assert len(set(modes)) == len(modes) and set(modes) <= set(FAILURE_MODES)
    # depth estimation has none yet: docs/tasks.md says why
    assert set(FAILURE_MODES) - set(modes) == {"depth-estimation"}
    assert "no depth-estimation example" in (ROOT / "docs" / "tasks.md").read_text()
    assert markdown_table() in (ROOT / "docs" / "tasks.md").read_text()
    for ex in EXAMPLES:
        assert example(ex.mode) is ex and example(ex.label) is ex
        ex.config()  # valid settings
    with pytest.raises(ValueError, match="no example of failure mode 'nope'; expected one of: "):
        example("nope")


def test_demo_example_flag(tmp_path, capsys):
    assert main(["demo", "--example", "nope", "--store", str(tmp_path), "--port", "0"]) == 2
    assert "no example of failure mode 'nope'" in capsys.readouterr().err


def test_demo_opens_an_example_and_its_picker_opens_the_others(tmp_path):
    first = EXAMPLES[0]
    app = launch.demo(port=0, store=tmp_path, block=False, out=io.StringIO(), example=first.mode)
    try:
        assert app.state.trial.config == first.config()
        picker = app.picker
        assert picker is not None and picker.example.options == tuple(ex.label for ex in EXAMPLES)
        picker.example.value = EXAMPLES[-1].label
        assert picker.open_example()
        assert app.state.trial.config == EXAMPLES[-1].config()
        assert EXAMPLES[-1].shows in picker.info.content
    finally:
        app.close()


def _shows(ex, trial: Trial) -> str:
    """Why the example's trial counts as its failure mode (an assertion error names what is missing)."""
    labels = trial.sim_private.labels
    acc = trial.accepted_rollout()
    verdict = trial.outputs["execute"].verdict if trial.outputs.get("execute") is not None else None
    if ex.mode == "video-generation-quality":
        assert acc is not None and labels[acc] != "clean", f"accepted {acc}: {labels[acc] if acc is not None else '-'}"
        return f"accepted rollout {acc} is {labels[acc]}"
    if ex.mode == "vlm-keypoint-referring":
        clean = [i for i, lab in enumerate(labels) if lab == "clean"]
        costs = {i: _true_cost(trial, i) for i in clean}
        bad = [i for i, c in costs.items() if c > trial.config.eps]
        assert len(bad) >= len(clean) // 2, f"the program holds on most clean rollouts' true tracks: {costs}"
        return f"clean rollouts {bad} violate the program even on their true tracks"
    if ex.mode == "depth-estimation":
        assert acc is not None and labels[acc] == "clean" and verdict is not None and not verdict.success
        err = rollout_errors(trial, acc, trial.config.task, trial.config.seed)
        e2, e3 = float(np.median(err.err2d_px)), float(np.nanmedian(err.err3d_m))
        assert e2 <= 3.0 and e3 >= 0.01, f"2D median {e2:.1f} px, 3D median {1000 * e3:.0f} mm"
        return f"2D {e2:.1f} px but 3D {1000 * e3:.0f} mm"
    if ex.mode == "retargeting-failure":
        assert acc is not None and labels[acc] == "clean" and verdict is not None and not verdict.success
        err = rollout_errors(trial, acc, trial.config.task, trial.config.seed)
        e3 = float(np.nanmedian(err.err3d_m))
        assert e3 <= 0.005, f"3D median {1000 * e3:.1f} mm: the lifting, not the retargeting"
        return f"clean rollout {acc} accepted and lifted to {1000 * e3:.1f} mm, execution failed: {verdict.reason}"
    assert acc is None and verdict is None, (acc, verdict)  # "other" here: nothing accepted
    return "nothing accepted"


def _true_cost(trial: Trial, i: int) -> float:
    """Eq. 4 of the trial's program on rollout i's true keypoint tracks."""
    xyz = keypoint_tracks(trial.world, trial.sim_private, i, trial.outputs["keypoints"],
                          rendered_depth(trial.world, trial.sim_private, i))
    return truth_cost(trial, i, xyz)


@pytest.mark.slow
@pytest.mark.parametrize("ex", EXAMPLES, ids=[ex.mode for ex in EXAMPLES])
def test_each_example_shows_its_failure_mode(ex):
    with Trial(ex.config()) as trial:
        trial.run_all()
        assert _shows(ex, trial)


@pytest.mark.slow
def test_the_demo_trial_succeeds():
    # What `emboalign-viz demo` and `run --task stack --seed 0` show first: a clean rollout is
    # accepted and the executed stack succeeds (issue 10 item 7).
    with Trial(PipelineConfig(task="stack", seed=0)) as trial:
        trial.run_all()
        acc = trial.accepted_rollout()
        assert acc is not None and trial.sim_private.labels[acc] == "clean"
        verdict = trial.outputs["execute"].verdict
        assert verdict.success, verdict.reason
