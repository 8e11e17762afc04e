"""Picking backends by name (`pipeline.graph.backends`): validation, lazy loading, stored and restored."""

from __future__ import annotations

import pytest
import torch

from pipeline.core.config import PipelineConfig
from pipeline.graph.backends import BackendChoice, Lazy, apply_choice
from pipeline.graph.trial import Trial

SMALL = PipelineConfig(n_rollouts=3, n_frames=12)


def test_bad_names_say_what_is_expected():
    with pytest.raises(ValueError, match=r"--plausibility: unknown backend 'vjepa3'; expected one of embedded, vjepa2"):
        BackendChoice(plausibility="vjepa3").validate()
    with pytest.raises(ValueError, match="--depth: files needs a value"):
        BackendChoice(depth="files").validate()
    assert BackendChoice().is_embedded and not BackendChoice(tracking="cotracker3").is_embedded
    assert BackendChoice.from_dict({"vlm": "openai:gpt-4o", "unknown": "x"}).vlm == "openai:gpt-4o"


def test_a_real_backend_loads_on_first_use_and_names_the_result(transformers, tmp_path):
    torch.manual_seed(0)
    cfg = transformers.VJEPA2Config(crop_size=32, patch_size=16, frames_per_clip=8, tubelet_size=2, hidden_size=32,
                                    num_attention_heads=4, num_hidden_layers=1, pred_hidden_size=32,
                                    pred_num_attention_heads=4, pred_num_hidden_layers=1, num_pooler_layers=1)
    transformers.VJEPA2Model(cfg).eval().save_pretrained(tmp_path / "vjepa2-tiny")
    name = f"vjepa2:{tmp_path / 'vjepa2-tiny'}"
    with Trial(SMALL) as trial:
        embedded_fp = trial.fingerprint("plausibility")
        apply_choice(trial, BackendChoice(plausibility=name))
        lazy = trial.backends.plausibility
        assert isinstance(lazy, Lazy) and lazy.name == name and not lazy.loaded
        assert trial.fingerprint("plausibility") != embedded_fp  # another backend: another result
        for stage in ("observation", "rollouts", "plausibility"):
            rec = trial.run_stage(stage)
            assert rec.state == "done", rec
        assert lazy.loaded
        plaus = trial.outputs["plausibility"].plausibility
        assert plaus.backend.startswith("vjepa2:") and trial.records["plausibility"].backend == plaus.backend
        assert plaus.s_vis.shape == (SMALL.n_rollouts,)


def test_the_choice_is_stored_and_a_reopened_session_uses_it(tmp_path):
    from emboalign_viz.app.restore import trial_from_session
    from emboalign_viz.store import Session, SessionStore

    choice = BackendChoice(tracking="cotracker3:/nowhere/co-tracker", vlm="openai:some-model")
    session = SessionStore(tmp_path).create(SMALL, "stack", task="stack")
    session.set_backends(choice.to_dict())
    reopened = Session.load(session.path)
    assert BackendChoice.from_dict(reopened.backends) == choice
    trial = trial_from_session(reopened)
    try:
        assert trial.backends.tracker.name == "cotracker3:/nowhere/co-tracker" and not trial.backends.tracker.loaded
        assert trial.backends.names["vlm"] == "openai:some-model"
        # Using it says how to get the missing model instead of failing obscurely.
        with pytest.raises(Exception, match="(?i)co-tracker|cotracker"):
            trial.backends.tracker.get()
    finally:
        trial.close()


def test_run_refuses_an_unknown_backend_name(capsys):
    from emboalign_viz.cli.main import main

    assert main(["run", "--plausibility", "bogus", "--n", "2", "--frames", "8"]) == 2
    assert "--plausibility: unknown backend 'bogus'" in capsys.readouterr().err


def test_depth_anything_through_the_stage_graph_calibrates_on_the_observation(transformers, tmp_path):
    """--depth depth-anything:PATH: the lifted tracks come from the model, calibrated at frame 0."""
    import numpy as np

    torch.manual_seed(0)
    bb = transformers.Dinov2Config(image_size=56, patch_size=14, hidden_size=32, num_hidden_layers=4,
                                   num_attention_heads=2, intermediate_size=64, out_indices=[1, 2, 3, 4],
                                   reshape_hidden_states=False)
    cfg = transformers.DepthAnythingConfig(backbone_config=bb, patch_size=14, reassemble_hidden_size=32,
                                           neck_hidden_sizes=[8, 16, 32, 64], fusion_hidden_size=16, head_hidden_size=8)
    transformers.DepthAnythingForDepthEstimation(cfg).eval().save_pretrained(tmp_path / "da-tiny")
    name = f"depth-anything:{tmp_path / 'da-tiny'}"
    with Trial(SMALL) as trial:
        apply_choice(trial, BackendChoice(depth=name))
        for stage in ("observation", "keypoints", "rollouts", "plausibility", "tracking", "depth"):
            rec = trial.run_stage(stage)
            assert rec.state == "done", rec
        assert trial.records["depth"].backend == name
        tr3 = trial.outputs["depth"].tracks[0]
        assert tr3.backend == name and np.isfinite(tr3.xyz[0]).all()


def test_a_grasp_predictor_by_entry_point(tmp_path):
    """--grasp contact-graspnet:FILE:FUNCTION loads a hand-installed predictor through the adapter."""
    pred = tmp_path / "my_cgn.py"
    pred.write_text("def predict(points):\n    raise RuntimeError('called')\n")
    choice = BackendChoice(grasp=f"contact-graspnet:{pred}:predict").validate()
    with Trial(SMALL) as trial:
        apply_choice(trial, choice)
        assert trial.backends.grasp.name == f"contact-graspnet:{pred}:predict"
        assert trial.backends.names["grasp"] == choice.grasp
    with pytest.raises(ValueError, match="contact-graspnet needs a value"):
        BackendChoice(grasp="contact-graspnet").validate()
