"""The learned latent world model (the embedded plausibility backend): training, weights, scoring, errors."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.core.config import PipelineConfig
from pipeline.core.types import Rollout, RolloutSet
from pipeline.graph.backends import embedded_backends
from pipeline.plausibility import BACKENDS, LatentWorldConfig, LatentWorldModel, WeightsError
from pipeline.plausibility.eq3 import anchor_indices, cosine_discrepancy, patch_discrepancy
from pipeline.plausibility.latent_world import SHIPPED_SHA256, SHIPPED_WEIGHTS
from pipeline.plausibility.training import TRAIN_SEED_MIN, TrainConfig, train_world_model
from pipeline.plausibility.world_model import (
    Encoder,
    Predictor,
    WorldModelSpec,
    module_tensors,
    read_weights,
    save_weights,
    sha256_file,
)
from pipeline.sim import clean_videos, generate_rollouts, make_world

TINY = TrainConfig(spec=WorldModelSpec(work_size=(64, 48), width=8, dim=8, context=4, predict=2, hidden=8),
                   world_seeds=(TRAIN_SEED_MIN,), tasks=("stack",), rollouts_per_world=2, frames=12,
                   batch=2, windows_per_clip=3, crop=32, warmup=5, lr=1e-2, steps=60)


def rollout_set(videos: list[np.ndarray]) -> RolloutSet:
    return RolloutSet(rollouts=tuple(Rollout(index=i, frames=v, fps=8.0, backend="test") for i, v in enumerate(videos)),
                      backend="test", seed=0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("wm") / "tiny.bin"
    return train_world_model(out, TINY)


@pytest.fixture(scope="module")
def shipped():
    return LatentWorldModel()


def test_tiny_training_loss_falls(tiny):
    assert len(tiny.losses) == TINY.steps and np.all(np.isfinite(tiny.losses))
    first, last = np.mean(tiny.losses[:5]), np.mean(tiny.losses[-5:])
    assert last < 0.7 * first, (first, last)
    spec, tensors, meta = read_weights(tiny.path)
    assert spec == TINY.spec and meta["train"]["world_seeds"] == [TRAIN_SEED_MIN]
    assert {k.split(".")[0] for k in tensors} == {"encoder", "target", "predictor"}
    # the target encoder is the EMA of the encoder: close to it, not equal to it
    diff = [float((tensors["encoder." + k[7:]] - tensors[k]).abs().max()) for k in tensors if k.startswith("target.")]
    assert 0 < max(diff)


def test_training_is_deterministic_for_a_seed(tiny, tmp_path):
    cfg = replace(TINY, steps=6)
    a = train_world_model(tmp_path / "a.bin", cfg)
    b = train_world_model(tmp_path / "b.bin", cfg)
    c = train_world_model(tmp_path / "c.bin", replace(cfg, seed=1))
    assert a.sha256 == b.sha256 == sha256_file(tmp_path / "b.bin")
    assert (tmp_path / "a.bin").read_bytes() == (tmp_path / "b.bin").read_bytes()
    assert c.sha256 != a.sha256


def test_training_refuses_evaluation_seeds(tmp_path):
    with pytest.raises(ValueError, match="evaluation seeds"):
        train_world_model(tmp_path / "x.bin", replace(TINY, world_seeds=(3,)))


def test_clean_videos_are_deterministic_frames():
    w = make_world("stack", TRAIN_SEED_MIN)
    a, b = clean_videos(w, 2, 12, seed=1), clean_videos(w, 2, 12, seed=1)
    assert len(a) == 2 and a[0].shape == (12, w.height, w.width, 3) and a[0].dtype == np.uint8
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], a[1])


def test_shipped_weights_load_and_score(shipped):
    assert SHIPPED_WEIGHTS.is_file() and SHIPPED_WEIGHTS.stat().st_size < 4_000_000
    assert shipped.sha256 == SHIPPED_SHA256 == sha256_file(SHIPPED_WEIGHTS)
    assert shipped.name == f"embedded:latent-world-model@{SHIPPED_SHA256[:12]}"
    assert BACKENDS["embedded"] == "pipeline.plausibility.latent_world:LatentWorldModel"
    spec, _, meta = read_weights(SHIPPED_WEIGHTS)
    assert min(meta["train"]["world_seeds"]) >= TRAIN_SEED_MIN  # never an evaluation seed
    assert (spec.context, spec.predict) == (PipelineConfig().plausibility_context, PipelineConfig().plausibility_predict)
    videos, private = generate_rollouts(make_world("stack", 7), n=16, t=48, seed=7)
    pick = [private.labels.index("clean"), private.labels.index("teleport")]
    p = shipped.score(rollout_set([videos[i] for i in pick]))
    assert p.backend == shipped.name and p.context == 8 and p.predict == 4
    np.testing.assert_array_equal(p.anchors, anchor_indices(48, 8, 4, 2))
    assert p.per_anchor.shape == (2, len(p.anchors)) and np.all(np.isfinite(p.per_anchor))
    assert np.all((p.s_vis >= 0) & (p.s_vis <= 2))
    np.testing.assert_allclose(p.s_vis, p.per_anchor.mean(axis=1))
    # the teleport's jump is where it is most surprising
    jump = private.rollouts[pick[1]].params["frame"]
    worst = p.anchors[int(np.argmax(p.per_anchor[1]))]
    assert jump - 4 <= worst < jump + 1, (jump, worst)
    again = shipped.score(rollout_set([videos[i] for i in pick]))
    np.testing.assert_array_equal(p.s_vis, again.s_vis)


def test_embedded_choice_builds_the_world_model():
    b = embedded_backends(PipelineConfig(), lambda i: None)
    assert isinstance(b.plausibility, LatentWorldModel)
    assert b.names["plausibility"].startswith("embedded:latent-world-model@")


def test_short_rollouts_keep_the_anchor_error(shipped):
    frames = np.zeros((10, 240, 320, 3), np.uint8)
    with pytest.raises(ValueError, match="at least C \\+ M = 12 frames"):
        shipped.score(rollout_set([frames]))


def test_missing_weights_name_the_file_the_hash_and_the_fix(tmp_path):
    missing = tmp_path / "nope.bin"
    with pytest.raises(WeightsError) as e:
        LatentWorldModel(LatentWorldConfig(weights=str(missing), sha256="ab" * 32))
    msg = str(e.value)
    assert str(missing) in msg and "ab" * 32 in msg and "emboalign-viz world-model train" in msg and "missing" in msg


def test_corrupt_or_other_weights_are_errors(tmp_path):
    bad = tmp_path / "bad.bin"
    data = bytearray(SHIPPED_WEIGHTS.read_bytes())
    data[-1] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match=f"expected {SHIPPED_SHA256}.*world-model train"):
        LatentWorldModel(LatentWorldConfig(weights=str(bad)))
    bad.write_bytes(b"not weights at all")
    with pytest.raises(WeightsError, match="bad magic.*world-model train"):
        LatentWorldModel(LatentWorldConfig(weights=str(bad), sha256=None))
    bad.write_bytes(SHIPPED_WEIGHTS.read_bytes()[:5000])  # truncated
    with pytest.raises(WeightsError, match="does not load"):
        LatentWorldModel(LatentWorldConfig(weights=str(bad), sha256=None))


def test_mismatched_shapes_and_sizes_are_errors(tmp_path):
    spec = WorldModelSpec()
    small = replace(spec, dim=8)
    torch.manual_seed(0)
    tensors = module_tensors(Encoder(small), Encoder(small), Predictor(small))
    path = tmp_path / "wrong.bin"
    sha = save_weights(path, spec, tensors, {})  # header says dim 16, tensors are dim 8
    with pytest.raises(WeightsError, match="shape .*expected.*world-model train"):
        LatentWorldModel(LatentWorldConfig(weights=str(path), sha256=sha))
    with pytest.raises(WeightsError, match="context C = 8, the pipeline asks for 6"):
        LatentWorldModel(LatentWorldConfig(context=6))


def test_weights_file_is_plain_and_stable(tmp_path):
    spec = WorldModelSpec()
    torch.manual_seed(0)
    tensors = module_tensors(Encoder(spec), Encoder(spec), Predictor(spec))
    a = save_weights(tmp_path / "a.bin", spec, tensors, {"x": 1})
    b = save_weights(tmp_path / "b.bin", spec, tensors, {"x": 1})
    assert a == b
    spec2, t2, meta = read_weights(tmp_path / "a.bin")
    assert spec2 == spec and meta == {"x": 1}
    for k, v in tensors.items():
        torch.testing.assert_close(t2[k], v)


def test_patch_discrepancy_means_all_or_the_top_k():
    rng = np.random.default_rng(0)
    zp = rng.normal(size=(2, 3, 10, 5))
    zo = zp.copy()
    zo[0, 1, 4] = -zo[0, 1, 4]  # one patch exactly opposite
    d = cosine_discrepancy(zp, zo)
    np.testing.assert_allclose(patch_discrepancy(zp, zo), d.mean(-1))
    top1 = patch_discrepancy(zp, zo, top_k=1)
    assert top1[0, 1] == pytest.approx(2.0) and patch_discrepancy(zp, zo)[0, 1] == pytest.approx(0.2)
    np.testing.assert_allclose(top1[1], 0.0, atol=1e-12)
    np.testing.assert_allclose(patch_discrepancy(zp, zo, top_k=2)[0, 1], 1.0)
    with pytest.raises(ValueError, match="top_k"):
        patch_discrepancy(zp, zo, top_k=0)


def test_cli_refuses_evaluation_seeds(capsys):
    from emboalign_viz.cli.main import main

    assert main(["world-model", "train", "--seeds", "0-3", "--steps", "1"]) == 2
    assert "evaluation seeds" in capsys.readouterr().err


def test_cli_trains_and_prints_the_hash(tmp_path, capsys):
    from emboalign_viz.cli.main import main

    out = tmp_path / "w.bin"
    assert main(["world-model", "train", "--seeds", "10000", "--steps", "2", "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["path"] == str(out) and res["sha256"] == sha256_file(out) and res["world_seeds"] == [10000]
    assert res["steps"] == 2 and not res["shipped"]
    assert LatentWorldModel(LatentWorldConfig(weights=str(out), sha256=res["sha256"])).sha256 == res["sha256"]


def test_warping_predictor_starts_as_the_identity():
    spec = WorldModelSpec(warp=1)
    torch.manual_seed(0)
    p = Predictor(spec)
    with torch.no_grad():
        p.out.weight.zero_()
        p.out.bias.zero_()
        z = torch.randn(2, spec.context, spec.dim, 6, 8)
        torch.testing.assert_close(p(z), z[:, -1:].expand(2, spec.predict, spec.dim, 6, 8), atol=1e-4, rtol=0)
        p.flow.bias.copy_(torch.tensor([1.0, 0.0] * spec.predict))  # every patch's content from one patch right
        np.testing.assert_allclose(p(z)[0, 0, :, :, :-1].numpy(), z[0, -1, :, :, 1:].numpy(), atol=1e-4)
