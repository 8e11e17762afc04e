"""Import with masks from SAM prompted by boxes (a tiny random SAM: shapes and bookkeeping only)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from emboalign_viz.cli.imports import import_scene
from pipeline.observation.files import SceneImportError


def _tiny_sam():
    transformers = pytest.importorskip("transformers")
    import torch

    torch.manual_seed(0)
    S = 64
    cfg = transformers.SamConfig(
        vision_config=transformers.SamVisionConfig(hidden_size=32, output_channels=32, num_hidden_layers=2,
                                                   num_attention_heads=4, image_size=S, patch_size=16, window_size=2,
                                                   global_attn_indexes=[1], num_pos_feats=16, mlp_dim=64),
        prompt_encoder_config=transformers.SamPromptEncoderConfig(hidden_size=32, image_size=S, patch_size=16,
                                                                  mask_input_channels=4),
        mask_decoder_config=transformers.SamMaskDecoderConfig(hidden_size=32, mlp_dim=64, num_attention_heads=4,
                                                              iou_head_hidden_dim=32))
    return transformers.SamModel(cfg).eval()


def _boxes(scene) -> list[dict]:
    out = []
    for iid, name in scene.obs.instance_names.items():
        vv, uu = np.nonzero(scene.obs.instance_masks == iid)
        if len(uu):
            out.append({"name": name, "box": [float(uu.min()), float(vv.min()), float(uu.max()), float(vv.max())]})
    return out


def test_masks_from_sam_prompts(scene, tmp_path):
    prompts = tmp_path / "prompts.json"
    boxes = _boxes(scene)
    prompts.write_text(json.dumps(boxes))
    result = import_scene(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, extrinsics=scene.T_txt,
                          instruction="stack the blocks", sam_prompts=prompts, store=tmp_path / "store",
                          sam_model=_tiny_sam())
    from emboalign_viz.store import Session

    session = Session.load(result["session"])
    obs = session.load_output("observation")
    assert sorted(obs.instance_names.values()) == sorted(b["name"] for b in boxes)
    assert obs.instance_masks.shape == scene.obs.depth.shape
    info = json.loads((session.path / "import" / "scene.json").read_text())
    assert info["masks_backend"].startswith("sam") and info["sam_prompts"].endswith("prompts.json")


def test_bad_sam_prompts_name_the_file_and_entry(scene, tmp_path):
    prompts = tmp_path / "bad.json"
    prompts.write_text(json.dumps([{"name": "red_block"}]))
    with pytest.raises(SceneImportError, match=r"bad\.json.*\[0\].*box"):
        import_scene(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, instruction="x",
                     sam_prompts=prompts, store=tmp_path / "store", sam_model=object())
    prompts.write_text(json.dumps([{"name": "red_block", "box": [10, 10, 9999, 20]}]))
    with pytest.raises(SceneImportError, match=r"bad\.json"):
        import_scene(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, instruction="x",
                     sam_prompts=prompts, store=tmp_path / "store", sam_model=_tiny_sam())
    assert not (tmp_path / "store").exists() or not any((tmp_path / "store").iterdir())
