"""Wan image-to-video (a tiny random Wan2.2-style pipeline built here) and the external-command
video generator (a Python script that writes mp4s with cv2.VideoWriter)."""

from __future__ import annotations

import sys
import textwrap
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.core.context import Cancelled, StageContext
from pipeline.core.model_io import ExternalCommandError, WeightsMissing
from pipeline.core.types import Camera, Observation
from pipeline.core.video import decode_mp4
from pipeline.rollouts.command import ExternalCommandVideos, ExternalVideosConfig
from pipeline.rollouts.frames import resample_frames
from pipeline.rollouts.wan import WanI2VConfig, WanI2VGenerator, generation_size, wan_frame_rules

H, W = 48, 64


def observation(instruction: str = "put the green block on the red block") -> Observation:
    rng = np.random.default_rng(0)
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    return Observation(
        rgb=rng.integers(0, 255, (H, W, 3), dtype=np.uint8), depth=np.ones((H, W), np.float32),
        camera=Camera(K=K, T_world_cam=np.eye(4), width=W, height=H), instruction=instruction,
        instance_masks=np.zeros((H, W), np.int32), instance_names={}, backend="test",
    )


# ------------------------------------------------------------------------------------------------
# Frame-count and size rules
# ------------------------------------------------------------------------------------------------


def test_wan_frame_rules_round_up() -> None:
    assert wan_frame_rules(48, 240, 320) == (49, 240, 320)
    assert wan_frame_rules(49, 241, 330) == (49, 256, 336)
    assert wan_frame_rules(50, 1, 1) == (53, 16, 16)
    assert wan_frame_rules(1, 16, 16) == (1, 16, 16)
    assert wan_frame_rules(81, 480, 832) == (81, 480, 832)
    assert wan_frame_rules(48, 240, 320, spatial_multiple=32) == (49, 256, 320)  # Wan2.2-TI2V-5B
    for t in range(1, 40):
        f, _, _ = wan_frame_rules(t, 16, 16)
        assert f >= t and (f - 1) % 4 == 0 and f - t < 4
    with pytest.raises(ValueError):
        wan_frame_rules(0, 16, 16)


def test_generation_size_keeps_aspect_near_max_area() -> None:
    h, w = generation_size(240, 320, WanI2VConfig(), 16)
    assert (h, w) == (560, 736) and h % 16 == 0 and w % 16 == 0
    assert generation_size(240, 320, WanI2VConfig(height=100, width=200), 32) == (128, 224)
    with pytest.raises(ValueError, match="both height and width"):
        generation_size(240, 320, WanI2VConfig(height=100), 16)


def test_generated_frames_fit_the_observation_like_folder_videos() -> None:
    """A 2:1 clip becomes a 4:3 observation by a centre crop (no stretch), the FolderVideos rule."""
    from pipeline.rollouts.frames import apply_plan, fit_to_observation, resample_plan

    clip = np.zeros((9, 100, 200, 3), np.uint8)
    clip[:, :, :33] = 255  # a white band on the left: cropped away
    clip[:, :, 100] = 128
    out = fit_to_observation(clip, 5, 60, 80)
    assert out.shape == (5, 60, 80, 3) and out[:, :, 0].max() < 255
    np.testing.assert_array_equal(out, apply_plan(clip, resample_plan(9, (200, 100), 5, (80, 60))))


def test_resample_frames_spans_the_clip() -> None:
    clip = np.arange(81)[:, None, None, None] * np.ones((1, 2, 2, 3), np.uint8)
    out = resample_frames(clip, 5)
    assert out[:, 0, 0, 0].tolist() == [0, 20, 40, 60, 80]


# ------------------------------------------------------------------------------------------------
# A tiny random Wan2.2-style I2V pipeline (two experts, no image encoder)
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_wan(transformers):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    pytest.importorskip("ftfy")
    from tokenizers import Tokenizer, models, pre_tokenizers

    chars = "abcdefghijklmnopqrstuvwxyz0123456789 ,."
    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, **{c: i + 3 for i, c in enumerate(chars)}}
    tk = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Split("", "isolated")
    tok = transformers.PreTrainedTokenizerFast(tokenizer_object=tk, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    torch.manual_seed(0)
    vae = diffusers.AutoencoderKLWan(
        base_dim=3, z_dim=16, dim_mult=[1, 1, 1, 1], num_res_blocks=1, temperal_downsample=[False, True, True]
    )

    def dit():
        return diffusers.WanTransformer3DModel(
            patch_size=(1, 2, 2), num_attention_heads=2, attention_head_dim=12, in_channels=36, out_channels=16,
            text_dim=32, freq_dim=256, ffn_dim=32, num_layers=2, cross_attn_norm=True,
            qk_norm="rms_norm_across_heads", rope_max_seq_len=32,
        )

    te = transformers.UMT5EncoderModel(
        transformers.UMT5Config(vocab_size=len(vocab), d_model=32, d_kv=8, d_ff=64, num_layers=1, num_heads=4,
                                relative_attention_num_buckets=8)
    )
    pipe = diffusers.WanImageToVideoPipeline(
        tokenizer=tok, text_encoder=te, vae=vae, scheduler=diffusers.FlowMatchEulerDiscreteScheduler(shift=5.0),
        image_processor=None, image_encoder=None, transformer=dit(), transformer_2=dit(), boundary_ratio=0.875,
    )
    for module in (te, vae, pipe.transformer, pipe.transformer_2):
        module.eval()  # built, not loaded: dropout would make sampling nondeterministic
    pipe.set_progress_bar_config(disable=True)
    return pipe


TINY = WanI2VConfig(steps=2, max_area=32 * 32, max_sequence_length=16, native_fps=16.0, device="cpu")


def test_tiny_wan_generates_rollouts_at_the_observation_size(tiny_wan) -> None:
    seen: list[tuple[float, str]] = []
    gen = WanI2VGenerator(TINY, pipeline=tiny_wan)
    rs = gen.generate(observation(), n=2, t=6, seed=5, ctx=StageContext(on_progress=lambda f, s: seen.append((f, s))))
    assert rs.count == 2 and rs.backend == "wan-i2v:Wan-AI/Wan2.2-TI2V-5B-Diffusers" and rs.seed == 5
    for i, r in enumerate(rs.rollouts):
        assert r.index == i and r.frames.shape == (6, H, W, 3) and r.frames.dtype == np.uint8
        np.testing.assert_array_equal(r.frames, decode_mp4(r.video_mp4))
        assert r.fps == pytest.approx(16.0 * 5 / 8)  # 9 generated frames resampled to 6
    assert any("step 2/2" in s for _, s in seen) and seen[-1][0] == 1.0
    # rollout i is seeded with seed + i, so it does not depend on n
    again = gen.generate(observation(), n=1, t=6, seed=6)
    np.testing.assert_array_equal(again.rollouts[0].frames, rs.rollouts[1].frames)


def test_tiny_wan_generation_can_be_cancelled(tiny_wan) -> None:
    ctx = StageContext()
    ctx.on_progress = lambda f, s: ctx.cancel_event.set()
    with pytest.raises(Cancelled):
        WanI2VGenerator(TINY, pipeline=tiny_wan).generate(observation(), n=3, t=6, seed=0, ctx=ctx)


def test_wan_loads_a_saved_pipeline_folder(tiny_wan, tmp_path) -> None:
    pytest.importorskip("accelerate", reason="diffusers loads Wan's transformer only with accelerate (models extra)")
    tiny_wan.save_pretrained(tmp_path / "wan")
    gen = WanI2VGenerator(WanI2VConfig(**{**TINY.__dict__, "model_id": str(tmp_path / "wan"), "dtype": "float32"}))
    assert gen.spatial_multiple() == 16
    a = gen.generate(observation(), n=1, t=5, seed=1).rollouts[0].frames
    b = WanI2VGenerator(TINY, pipeline=tiny_wan).generate(observation(), n=1, t=5, seed=1).rollouts[0].frames
    np.testing.assert_array_equal(a, b)


class RecordingPipe:
    """Stands in for a TI2V-5B-like pipeline (16x VAE, patch 2): records each call's arguments."""

    vae_scale_factor_spatial = 16
    vae_scale_factor_temporal = 4
    transformer = SimpleNamespace(config=SimpleNamespace(patch_size=(1, 2, 2)))
    transformer_2 = None

    def __init__(self) -> None:
        self.calls: list[dict] = []

    def __call__(self, *, image, prompt, negative_prompt, height, width, num_frames, num_inference_steps,
                 guidance_scale, generator, output_type, max_sequence_length, callback_on_step_end):
        self.calls.append(dict(size=image.size, prompt=prompt, height=height, width=width, num_frames=num_frames,
                               seed=generator.initial_seed(), output_type=output_type))
        for step in range(num_inference_steps):
            callback_on_step_end(self, step, 0, {})
        ramp = np.linspace(0.0, 1.0, num_frames, dtype=np.float32)[:, None, None, None]
        return SimpleNamespace(frames=np.broadcast_to(ramp, (1, num_frames, height, width, 3)).copy())


def test_wan_adapter_rounds_sizes_up_for_a_ti2v_like_pipeline(transformers) -> None:
    pytest.importorskip("torch")
    pipe = RecordingPipe()
    gen = WanI2VGenerator(WanI2VConfig(steps=3, max_area=100 * 130), pipeline=pipe)
    rs = gen.generate(observation("open the lid"), n=2, t=10, seed=7)
    assert [c["seed"] for c in pipe.calls] == [7, 8]
    c = pipe.calls[0]
    assert (c["num_frames"], c["height"], c["width"]) == (13, 128, 160)  # 10 -> 4k+1; multiples of 32
    assert c["size"] == (160, 128) and c["prompt"] == "open the lid" and c["output_type"] == "np"
    ramp = rs.rollouts[0].frames[:, 0, 0, 0].astype(int)
    assert ramp[0] < 8 and ramp[-1] > 245 and (np.diff(ramp) > 0).all()  # evenly over the whole clip


@pytest.mark.parametrize("model_id", ["Wan-AI/Wan2.2-TI2V-5B-Diffusers", "/nonexistent/wan"])
def test_wan_missing_weights_say_how_to_get_them(model_id: str) -> None:
    pytest.importorskip("diffusers")
    with pytest.raises(WeightsMissing, match=r"(?s)no weights for .*hf download"):
        WanI2VGenerator(WanI2VConfig(model_id=model_id, device="cpu")).load()


# ------------------------------------------------------------------------------------------------
# External command
# ------------------------------------------------------------------------------------------------

FAKE_VGM = textwrap.dedent(
    """
    import argparse, os, sys
    import cv2, numpy as np
    p = argparse.ArgumentParser()
    for a in ("--image", "--prompt", "--n", "--seed", "--out", "--write", "--copy-prompt"):
        p.add_argument(a)
    a = p.parse_args()
    img = cv2.imread(a.image)
    assert img is not None and img.shape == (48, 64, 3), img
    if a.copy_prompt:
        with open(a.copy_prompt, "w") as f:
            f.write(a.prompt)
    n = int(a.write or a.n)
    for i in range(n):
        w = cv2.VideoWriter(os.path.join(a.out, f"sample_{i}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 12.0, (80, 60))
        for k in range(25):
            frame = np.full((60, 80, 3), 0, np.uint8)
            frame[..., 1] = 10 * k           # green encodes the frame index
            frame[..., 2] = 20 * i + int(a.seed)  # red encodes the video
            w.write(frame)
        w.release()
        print(f"PROGRESS {(i + 1) / n:.2f} wrote sample {i}", flush=True)
    """
)


@pytest.fixture()
def vgm(tmp_path) -> str:
    path = tmp_path / "fake_vgm.py"
    path.write_text(FAKE_VGM)
    return f"{sys.executable} {path} --image {{image}} --prompt {{instruction}} --n {{n}} --seed {{seed}} --out {{out_dir}}"


def test_external_videos_are_read_resampled_and_resized(vgm: str) -> None:
    seen: list[tuple[float, str]] = []
    gen = ExternalCommandVideos(ExternalVideosConfig(command=vgm, label="lvp"))
    rs = gen.generate(observation(), n=3, t=7, seed=4, ctx=StageContext(on_progress=lambda f, s: seen.append((f, s))))
    assert rs.backend == "external-videos:lvp" and rs.count == 3
    for i, r in enumerate(rs.rollouts):
        assert r.frames.shape == (7, H, W, 3)
        np.testing.assert_array_equal(r.frames, decode_mp4(r.video_mp4))
        green = r.frames[:, H // 2, W // 2, 1].astype(int)
        np.testing.assert_allclose(green, 10 * np.array([0, 4, 8, 12, 16, 20, 24]), atol=6)
        assert abs(int(r.frames[:, H // 2, W // 2, 0].mean()) - (20 * i + 4)) <= 6
        assert r.fps == pytest.approx(12.0 * 6 / 24)
    assert any("wrote sample 2" in s for _, s in seen)


def test_external_videos_pass_the_instruction_as_one_argument(vgm: str, tmp_path) -> None:
    keep = tmp_path / "prompt.txt"
    gen = ExternalCommandVideos(ExternalVideosConfig(command=f"{vgm} --copy-prompt {keep}"))
    gen.generate(observation("pour the cup's water into the bowl"), n=1, t=3, seed=0)
    assert keep.read_text() == "pour the cup's water into the bowl"


def test_external_videos_too_few_is_an_error(vgm: str) -> None:
    gen = ExternalCommandVideos(ExternalVideosConfig(command=vgm + " --write 1"))
    with pytest.raises(ExternalCommandError, match=r"asked for 3 videos, the command wrote 1 \(sample_0.mp4\)"):
        gen.generate(observation(), n=3, t=5, seed=0)


def test_external_videos_failure_and_timeout() -> None:
    bad = ExternalCommandVideos(ExternalVideosConfig(command=f"{sys.executable} -c \"import sys; sys.stderr.write('no GPU'); sys.exit(2)\""))
    with pytest.raises(ExternalCommandError, match="(?s)status 2.*no GPU"):
        bad.generate(observation(), n=1, t=3, seed=0)
    slow = ExternalCommandVideos(ExternalVideosConfig(command=f"{sys.executable} -c \"import time; time.sleep(30)\"", timeout_s=1.0))
    with pytest.raises(ExternalCommandError, match="timed out after 1 s"):
        slow.generate(observation(), n=1, t=3, seed=0)


def test_external_videos_cancel_kills_the_command() -> None:
    ctx = StageContext()
    threading.Timer(0.5, ctx.cancel_event.set).start()
    gen = ExternalCommandVideos(ExternalVideosConfig(command=f"{sys.executable} -c \"import time; time.sleep(30)\""))
    with pytest.raises(Cancelled):
        gen.generate(observation(), n=1, t=3, seed=0, ctx=ctx)
