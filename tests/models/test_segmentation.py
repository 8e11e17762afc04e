"""SAM / SAM2 segmentation on tiny random models: mask shapes, prompts, the instance-id image."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.observation.sam import (
    MaskPrompt,
    SamSegmenter,
    SegmentationConfig,
    instance_image,
    preprocess_image,
    prompt_inputs,
    validate_prompt,
)

S = 64  # model input side of the tiny models
H, W = 48, 80


def tiny_sam(transformers, seed: int = 0):
    torch.manual_seed(seed)
    cfg = transformers.SamConfig(
        vision_config=transformers.SamVisionConfig(
            hidden_size=32, output_channels=32, num_hidden_layers=2, num_attention_heads=4, image_size=S,
            patch_size=16, window_size=2, global_attn_indexes=[1], num_pos_feats=16, mlp_dim=64,
        ),
        prompt_encoder_config=transformers.SamPromptEncoderConfig(hidden_size=32, image_size=S, patch_size=16, mask_input_channels=4),
        mask_decoder_config=transformers.SamMaskDecoderConfig(hidden_size=32, mlp_dim=64, num_attention_heads=4, iou_head_hidden_dim=32),
    )
    return transformers.SamModel(cfg).eval()


def tiny_sam2(transformers, seed: int = 0):
    torch.manual_seed(seed)
    bb = transformers.Sam2HieraDetConfig(
        hidden_size=16, blocks_per_stage=[1, 2, 1, 1], embed_dim_per_stage=[16, 32, 64, 128],
        num_attention_heads_per_stage=[1, 1, 1, 1], global_attention_blocks=[2], window_size_per_stage=[4, 4, 4, 4],
        window_positional_embedding_background_size=[4, 4], image_size=[S, S],
    )
    vision = transformers.Sam2VisionConfig(
        backbone_config=bb, backbone_channel_list=[128, 64, 32, 16], fpn_hidden_size=32,
        backbone_feature_sizes=[[S // 4] * 2, [S // 8] * 2, [S // 16] * 2],
    )
    cfg = transformers.Sam2Config(
        vision_config=vision,
        prompt_encoder_config=transformers.Sam2PromptEncoderConfig(hidden_size=32, image_size=S, patch_size=16, mask_input_channels=4),
        mask_decoder_config=transformers.Sam2MaskDecoderConfig(hidden_size=32, mlp_dim=64, num_attention_heads=4, iou_head_hidden_dim=32),
    )
    return transformers.Sam2Model(cfg).eval()


@pytest.fixture
def image() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)


PROMPTS = (
    MaskPrompt("red_block", box=(10, 8, 40, 30)),
    MaskPrompt("cup", points=((60, 20),)),
    MaskPrompt("bowl", points=((30, 40), (5, 5)), labels=(1, 0), box=(20, 30, 50, 47)),
)


def test_sam_masks_have_the_image_shape_and_are_deterministic(transformers, image):
    seg = SamSegmenter(model=tiny_sam(transformers))
    a = seg.segment(image, PROMPTS)
    assert a.masks.shape == (3, H, W) and a.masks.dtype == bool
    assert a.scores.shape == (3,) and a.scores.dtype == np.float64
    assert a.instance_masks.shape == (H, W) and a.instance_masks.dtype == np.int32
    assert a.instance_names == {1: "red_block", 2: "cup", 3: "bowl"} and a.names == ("red_block", "cup", "bowl")
    assert set(np.unique(a.instance_masks)) <= {0, 1, 2, 3}
    assert a.backend == "sam:in-memory"
    b = seg.segment(image, PROMPTS)
    np.testing.assert_array_equal(a.masks, b.masks)
    np.testing.assert_array_equal(a.scores, b.scores)


def test_sam_box_prompt_gives_a_mask(transformers, image):
    box_only = SamSegmenter(model=tiny_sam(transformers)).segment(image, [PROMPTS[0]])
    assert box_only.masks.shape == (1, H, W)
    ids, _ = instance_image(box_only.masks, box_only.scores, box_only.names)
    np.testing.assert_array_equal(ids, box_only.instance_masks)


def test_sam2_masks_have_the_image_shape(transformers, image, tmp_path):
    model = tiny_sam2(transformers)
    model.save_pretrained(tmp_path / "tiny-sam2")
    seg = SamSegmenter(SegmentationConfig(checkpoint=str(tmp_path / "tiny-sam2")))
    out = seg.segment(image, PROMPTS[:2])
    assert seg.kind == "sam2" and out.backend == "sam2:tiny-sam2"
    assert out.masks.shape == (2, H, W) and out.instance_masks.shape == (H, W)


def test_preprocess_keeps_aspect_and_pads_for_sam():
    x, (h, w) = preprocess_image(np.full((H, W, 3), 255, np.uint8), S, pad=True)
    assert x.shape == (1, 3, S, S) and (h, w) == (round(H * S / W), S)
    assert torch.all(x[0, :, h:] == 0)  # padding after normalisation
    assert torch.allclose(x[0, 0, :h], torch.tensor((1 - 0.485) / 0.229))
    x2, hw2 = preprocess_image(np.zeros((H, W, 3), np.uint8), S, pad=False)
    assert x2.shape == (1, 3, S, S) and hw2 == (S, S)


def test_preprocess_and_prompts_agree_with_sam_processor(transformers):
    """Our torch preprocessing against transformers' SamProcessor on its PIL image processor."""
    from transformers.models.sam.image_processing_pil_sam import SamImageProcessorPil

    yy, xx = np.mgrid[0:H, 0:W]
    smooth = np.stack([xx * 3, yy * 5, (xx + yy) * 2], -1).astype(np.uint8)  # resampling filters differ on noise
    proc = transformers.SamProcessor(image_processor=SamImageProcessorPil(
        size={"longest_edge": S}, pad_size={"height": S, "width": S},
        mask_size={"longest_edge": S // 4}, mask_pad_size={"height": S // 4, "width": S // 4}))
    p = PROMPTS[2]
    ref = proc(images=smooth, input_points=[[list(map(list, p.points))]], input_labels=[[list(p.labels)]],
               input_boxes=[[list(p.box)]], return_tensors="pt")
    x, (h, w) = preprocess_image(smooth, S, pad=True)
    assert (h, w) == tuple(ref["reshaped_input_sizes"][0].tolist())
    assert (x - ref["pixel_values"]).abs().max() < 0.05
    ours = prompt_inputs(p, (w / W, h / H))
    torch.testing.assert_close(ours["input_points"], ref["input_points"].float())
    torch.testing.assert_close(ours["input_boxes"], ref["input_boxes"].float())
    torch.testing.assert_close(ours["input_labels"], ref["input_labels"].long())


def test_instance_image_resolves_overlaps_by_score():
    m = np.zeros((3, 4, 6), bool)
    m[0, :, :4] = True  # low score, left
    m[1, :, 2:] = True  # high score, right: wins the overlap columns 2..3
    m[2, 0, 0] = True  # ties with mask 0: the earlier mask keeps the pixel
    ids, names = instance_image(m, [0.2, 0.9, 0.2], ["a", "b", "c"])
    assert ids.dtype == np.int32 and names == {1: "a", 2: "b", 3: "c"}
    np.testing.assert_array_equal(ids[:, :2], 1)
    np.testing.assert_array_equal(ids[:, 2:], 2)
    ids, _ = instance_image(m, [0.2, 0.9, 0.5], ["a", "b", "c"])
    assert ids[0, 0] == 3 and ids[1, 0] == 1
    assert np.all(instance_image(np.zeros((0, 4, 6), bool), [], [])[0] == 0)
    with pytest.raises(ValueError, match="as many scores"):
        instance_image(m, [0.1], ["a"])


@pytest.mark.parametrize(
    "prompt, match",
    [
        (MaskPrompt("cup", points=((W, 10),)), "outside the 80x48 image"),
        (MaskPrompt("cup", points=((5, -1),)), "outside"),
        (MaskPrompt("cup", box=(10, 10, 90, 20)), "inside the image"),
        (MaskPrompt("cup", box=(30, 10, 20, 20)), "u0 < u1"),
        (MaskPrompt("cup"), "at least one point or a box"),
        (MaskPrompt("cup", points=((5, 5),), labels=(1, 1)), "2 labels for 1 points"),
        (MaskPrompt("cup", points=((5, 5),), labels=(2,)), "labels should be 1"),
        (MaskPrompt("", points=((5, 5),)), "non-empty"),
    ],
)
def test_bad_prompts_are_rejected(prompt, match):
    with pytest.raises(ValueError, match=match):
        validate_prompt(prompt, H, W)


def test_segment_checks_prompts_before_running(transformers, image):
    seg = SamSegmenter(model=tiny_sam(transformers))
    with pytest.raises(ValueError, match="'mug': point"):
        seg.segment(image, [PROMPTS[0], MaskPrompt("mug", points=((500, 5),))])
    with pytest.raises(ValueError, match="prompts is empty"):
        seg.segment(image, [])


def test_missing_weights_say_how_to_get_them(transformers, tmp_path):
    with pytest.raises(FileNotFoundError, match="huggingface-cli download facebook/sam-vit-base"):
        SamSegmenter(SegmentationConfig(checkpoint=str(tmp_path / "none")))
    with pytest.raises(FileNotFoundError, match="huggingface-cli download facebook/sam2.1-hiera-small"):
        SamSegmenter(SegmentationConfig(checkpoint="facebook/sam2.1-hiera-small", cache_dir=str(tmp_path)))
