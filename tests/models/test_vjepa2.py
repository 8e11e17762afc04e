"""The V-JEPA-2 plausibility backend (Eq. 3) on a tiny random VJEPA2Model: shapes, leak-free context."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.core.types import Rollout, RolloutSet
from pipeline.plausibility.embedded import EmbeddedPlausibility, EmbeddedPlausibilityConfig
from pipeline.plausibility.latent_world import LatentWorldModel
from pipeline.plausibility.vjepa2 import (
    DEFAULT_CHECKPOINT,
    VJEPA2Plausibility,
    VJEPA2PlausibilityConfig,
    anchor_discrepancy,
    anchor_indices,
    plausibility_backend,
    preprocess_video,
)

C, M, T = 4, 2, 10


def tiny_vjepa2(transformers, seed: int = 0):
    torch.manual_seed(seed)
    cfg = transformers.VJEPA2Config(
        crop_size=32, patch_size=16, frames_per_clip=8, tubelet_size=2, hidden_size=32, num_attention_heads=4,
        num_hidden_layers=2, mlp_ratio=2.0, pred_hidden_size=32, pred_num_attention_heads=4,
        pred_num_hidden_layers=1, pred_mlp_ratio=2.0, num_pooler_layers=1,
    )
    return transformers.VJEPA2Model(cfg).eval()


def rollouts(n: int = 3, frames: int = T, seed: int = 0) -> RolloutSet:
    rng = np.random.default_rng(seed)
    rs = tuple(
        Rollout(index=i, frames=rng.integers(0, 256, (frames, 40, 56, 3), dtype=np.uint8), fps=10.0, backend="test")
        for i in range(n)
    )
    return RolloutSet(rollouts=rs, backend="test", seed=seed)


def backend(model, **kw) -> VJEPA2Plausibility:
    return VJEPA2Plausibility(VJEPA2PlausibilityConfig(context=C, predict=M, **kw), model=model)


def test_anchors_agree_with_embedded_backend():
    for frames, c, m, stride in [(48, 8, 4, 2), (10, 4, 2, 2), (13, 4, 2, 3), (6, 4, 2, 1)]:
        emb = EmbeddedPlausibility(EmbeddedPlausibilityConfig(context=c, predict=m, stride=stride))
        np.testing.assert_array_equal(anchor_indices(frames, c, m, stride), emb.anchors(frames))
    with pytest.raises(ValueError, match="at least C \\+ M"):
        anchor_indices(5, 4, 2, 2)


def test_discrepancy_is_zero_for_identical_latents():
    z = torch.randn(3, 5, 16)
    np.testing.assert_allclose(anchor_discrepancy(z, z, layernorm_target=False), 0.0, atol=1e-12)
    np.testing.assert_allclose(anchor_discrepancy(F.layer_norm(z, (16,)) * 7.0, z), 0.0, atol=1e-6)
    assert anchor_discrepancy(-z, z, layernorm_target=False) == pytest.approx(np.full(3, 2.0))
    with pytest.raises(ValueError, match="\\(B, n, D\\)"):
        anchor_discrepancy(z, z[:, :4])


def test_preprocess_resizes_crops_normalises_and_pads_time():
    frames = np.full((5, 48, 64, 3), 128, np.uint8)
    frames[-1] = 255
    x = preprocess_video(frames, crop=32, tubelet_size=2)
    assert x.shape == (6, 3, 32, 32) and x.dtype == torch.float32
    expected = (128 / 255 - 0.485) / 0.229
    assert torch.allclose(x[0, 0], torch.full((32, 32), expected), atol=1e-5)
    assert torch.equal(x[5], x[4])  # the padding repeats the last frame
    with pytest.raises(ValueError, match="uint8"):
        preprocess_video(frames.astype(np.float32), crop=32)


def test_score_shapes_name_and_batching(transformers):
    b = backend(tiny_vjepa2(transformers), batch_size=2)
    rs = rollouts()
    p = b.score(rs)
    assert p.s_vis.shape == (3,) and p.per_anchor.shape == (3, 3)
    np.testing.assert_array_equal(p.anchors, [3, 5, 7])
    assert (p.context, p.predict) == (C, M)
    assert np.all(np.isfinite(p.per_anchor)) and np.all(p.per_anchor >= 0)
    np.testing.assert_allclose(p.s_vis, p.per_anchor.mean(axis=1))
    assert p.backend.startswith("vjepa2:") and p.backend != EmbeddedPlausibility.name
    whole = backend(b.model, batch_size=64).score(rs)  # chunks of 2 clips cross rollouts; one chunk here
    np.testing.assert_allclose(p.per_anchor, whole.per_anchor, atol=1e-5)


def test_score_is_deterministic(transformers):
    b = backend(tiny_vjepa2(transformers))
    rs = rollouts(2)
    np.testing.assert_array_equal(b.score(rs).per_anchor, b.score(rs).per_anchor)


def test_save_and_reload_through_checkpoint_path(transformers, tmp_path):
    model = tiny_vjepa2(transformers)
    path = tmp_path / "tiny-vjepa2"
    model.save_pretrained(path)
    rs = rollouts(2)
    direct = backend(model).score(rs)
    loaded = plausibility_backend(f"vjepa2:{path}", context=C, predict=M)
    assert loaded.name == "vjepa2:tiny-vjepa2"
    again = loaded.score(rs)
    np.testing.assert_array_equal(direct.per_anchor, again.per_anchor)
    assert again.backend == "vjepa2:tiny-vjepa2"


def test_context_features_do_not_see_the_target_frames(transformers):
    b = backend(tiny_vjepa2(transformers))
    clips = b.preprocess(rollouts(1).rollouts[0].frames)[None, : C + M]
    changed = clips.clone()
    changed[:, C:] = torch.randn_like(changed[:, C:])
    assert torch.equal(b.encode_context(clips), b.encode_context(changed))
    pred, target = b.latents(clips)
    pred2, target2 = b.latents(changed)
    assert torch.equal(pred, pred2) and not torch.allclose(target, target2)

    # Negative control: HF's full-clip forward gathers the context after encoding everything.
    ctx_idx, tgt_idx = b._masks(1)
    with torch.inference_mode():
        naive = b.model(pixel_values_videos=clips, context_mask=[ctx_idx], target_mask=[tgt_idx])
        naive2 = b.model(pixel_values_videos=changed, context_mask=[ctx_idx], target_mask=[tgt_idx])
    assert naive.masked_hidden_state.shape == b.encode_context(clips).shape
    assert (naive.masked_hidden_state - naive2.masked_hidden_state).abs().max() > 1e-4


class OraclePredictor(torch.nn.Module):
    """Stands in for the predictor: returns the (layer-normed, rescaled) targets it should predict."""

    def __init__(self, encoder: torch.nn.Module):
        super().__init__()
        self.seen: list[torch.Tensor] = []
        encoder.register_forward_hook(lambda mod, args, kwargs_out: self.seen.append(kwargs_out.last_hidden_state))

    def forward(self, encoder_hidden_states, context_mask, target_mask):
        from transformers.modeling_outputs import BaseModelOutput

        idx = target_mask[0]
        full = next(h for h in reversed(self.seen) if h.shape[1] > int(idx.max()))
        t = torch.gather(full, 1, idx.unsqueeze(-1).expand(-1, -1, full.shape[-1]))
        return BaseModelOutput(last_hidden_state=3.0 * F.layer_norm(t, (t.shape[-1],)))


def test_score_is_zero_when_predictions_equal_targets(transformers):
    model = tiny_vjepa2(transformers)
    model.predictor = OraclePredictor(model.encoder)
    p = backend(model, batch_size=4).score(rollouts(2))
    np.testing.assert_allclose(p.per_anchor, 0.0, atol=1e-6)
    np.testing.assert_allclose(p.s_vis, 0.0, atol=1e-6)


def test_bfloat16_option_runs_close_to_float32(transformers):
    model = tiny_vjepa2(transformers)
    rs = rollouts(2)
    ref = backend(model).score(rs)
    half = backend(tiny_vjepa2(transformers), dtype="bfloat16").score(rs)
    assert half.per_anchor.shape == ref.per_anchor.shape and np.all(np.isfinite(half.per_anchor))
    np.testing.assert_allclose(half.s_vis, ref.s_vis, atol=0.1)


def test_missing_checkpoint_says_how_to_get_it(transformers, tmp_path):
    with pytest.raises(FileNotFoundError, match=f"huggingface-cli download {DEFAULT_CHECKPOINT}"):
        VJEPA2Plausibility(VJEPA2PlausibilityConfig(checkpoint=str(tmp_path / "no-such-folder")))
    with pytest.raises(FileNotFoundError, match="copy its Hugging Face cache"):
        plausibility_backend("vjepa2", cache_dir=str(tmp_path / "empty-cache"))


def test_bad_options_are_rejected(transformers):
    model = tiny_vjepa2(transformers)
    with pytest.raises(ValueError, match="multiple of the model's tubelet_size"):
        VJEPA2Plausibility(VJEPA2PlausibilityConfig(context=3, predict=2), model=model)
    with pytest.raises(ValueError, match="dtype"):
        VJEPA2Plausibility(VJEPA2PlausibilityConfig(dtype="int8"), model=model)
    with pytest.raises(ValueError, match="at least C \\+ M"):
        backend(model).score(rollouts(1, frames=5))
    with pytest.raises(ValueError, match="unknown backend"):
        plausibility_backend("vjepa3")
    assert isinstance(plausibility_backend("embedded"), LatentWorldModel)
    assert isinstance(plausibility_backend("fixed-features", context=C, predict=M), EmbeddedPlausibility)
