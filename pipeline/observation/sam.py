"""Instance masks on real images from SAM / SAM2 (transformers), prompted by points or boxes.

Each prompt (a name plus foreground / background points and / or a box, in image pixels) gives one
(H, W) bool mask; the masks become the (H, W) instance-id image of an `Observation` (id k + 1 for
prompt k, 0 for background; where masks overlap, the mask with the higher predicted IoU wins).

Preprocessing is our own, in torch, because `SamProcessor` / `Sam2Processor` need torchvision:
SAM resizes the longest side to the model's input size S (1024), normalises with ImageNet mean /
std and pads bottom-right to S x S; SAM2 resizes to S x S. Prompts are rescaled the same way and
the low-resolution logits are upsampled back to the image (SAM: crop off the padding first).

Weights are never downloaded here: fetch them on a machine with network (`huggingface-cli download
facebook/sam-vit-base`, or `facebook/sam2.1-hiera-small`), then copy the Hugging Face cache or pass
the local folder as `checkpoint`. transformers comes with `pip install 'emboalign-viz[models]'`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.context import StageContext
from pipeline.observation.prompts import MaskPrompt, Segmentation, instance_image, validate_prompt

DEFAULT_CHECKPOINT = "facebook/sam-vit-base"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class SegmentationConfig:
    """Which SAM / SAM2 weights, where they run, and how masks are chosen."""

    checkpoint: str = DEFAULT_CHECKPOINT  # hub id (read from the local HF cache) or a local folder; SAM or SAM2
    local_files_only: bool = True  # never reach the hub from the pipeline
    cache_dir: str | None = None  # HF cache to read hub ids from (None: the default cache)
    device: str = "cpu"
    mask_threshold: float = 0.0  # logit above which a pixel is in the mask
    multimask: bool = True  # a single-point prompt is ambiguous: take the best of 3 masks by predicted IoU


def _transformers() -> Any:
    try:
        import transformers
    except ImportError as e:
        raise ImportError("SAM segmentation needs transformers: pip install 'emboalign-viz[models]'.") from e
    return transformers


def load_sam(config: SegmentationConfig) -> torch.nn.Module:
    """Load a SAM (`SamModel`) or SAM2 (`Sam2Model`) checkpoint, never downloading.

    Raises:
        FileNotFoundError: the weights are not on this machine; the message says how to get them.
    """
    transformers = _transformers()
    try:
        return transformers.AutoModel.from_pretrained(
            config.checkpoint, local_files_only=config.local_files_only, cache_dir=config.cache_dir
        )
    except OSError as e:
        parts = config.checkpoint.split("/")
        is_hub_id = len(parts) == 2 and all(parts) and not os.path.exists(config.checkpoint)
        hub_id = config.checkpoint if is_hub_id else DEFAULT_CHECKPOINT
        raise FileNotFoundError(
            f"SAM weights {config.checkpoint!r} were not found on this machine "
            f"(local_files_only={config.local_files_only}, cache_dir={config.cache_dir!r}). "
            f"On a machine with network run `huggingface-cli download {hub_id}` (or `hf download ...`), "
            "then copy its Hugging Face cache (~/.cache/huggingface/hub) here or pass cache_dir, "
            f"or pass the downloaded folder as checkpoint. Cause: {e}"
        ) from e


def preprocess_image(
    rgb: np.ndarray, size: int, pad: bool, device: str | torch.device = "cpu"
) -> tuple[torch.Tensor, tuple[int, int]]:
    """(H, W, 3) uint8 -> ((1, 3, S, S) float32 pixel values, (h, w) of the resized image inside them).

    pad=True (SAM): longest side to S, aspect kept, zero-padded bottom-right after normalising.
    pad=False (SAM2): resized to S x S.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"preprocess_image: rgb should be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}.")
    H, W = rgb.shape[:2]
    if pad:
        scale = size / max(H, W)
        h, w = int(H * scale + 0.5), int(W * scale + 0.5)
    else:
        h, w = size, size
    x = torch.from_numpy(np.ascontiguousarray(rgb)).to(device).permute(2, 0, 1)[None].float().div_(255.0)
    x = F.interpolate(x, size=(h, w), mode="bilinear", antialias=True, align_corners=False)
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    x = (x - mean) / std
    if pad:
        x = F.pad(x, (0, size - w, 0, size - h))
    return x, (h, w)


def prompt_inputs(
    prompt: MaskPrompt, scale: tuple[float, float], device: str | torch.device = "cpu"
) -> dict[str, torch.Tensor]:
    """SAM prompt tensors of one prompt, in model-input pixels: (sx, sy) = resized / original size.

    Returns `input_points` (1, 1, n, 2) and `input_labels` (1, 1, n) when there are points, and
    `input_boxes` (1, 1, 4) when there is a box.
    """
    kw: dict[str, torch.Tensor] = {}
    if prompt.points:
        s = torch.tensor(scale, dtype=torch.float32, device=device)
        pts = torch.tensor(prompt.points, dtype=torch.float32, device=device) * s
        labels = prompt.labels or (1,) * len(prompt.points)
        kw["input_points"] = pts.view(1, 1, -1, 2)
        kw["input_labels"] = torch.tensor(labels, dtype=torch.int64, device=device).view(1, 1, -1)
    if prompt.box is not None:
        s = torch.tensor(tuple(scale) * 2, dtype=torch.float32, device=device)
        kw["input_boxes"] = (torch.tensor(prompt.box, dtype=torch.float32, device=device) * s).view(1, 1, 4)
    return kw


class SamSegmenter:
    """Masks from SAM or SAM2 (transformers) for point / box prompts; the image is encoded once."""

    def __init__(self, config: SegmentationConfig = SegmentationConfig(), model: torch.nn.Module | None = None):
        self.config = config
        if model is None:
            model = load_sam(config)
            source = config.checkpoint
        else:
            source = str(getattr(model.config, "_name_or_path", "") or "in-memory")
        kind = getattr(model.config, "model_type", "")
        if kind not in ("sam", "sam2"):
            raise ValueError(
                f"SamSegmenter: {source!r} is a {kind!r} model; expected a SAM ('sam') or SAM2 ('sam2') checkpoint."
            )
        self.kind = kind
        self.model = model.to(config.device).eval()
        self.size = int(model.config.prompt_encoder_config.image_size)
        self.name = f"{kind}:" + (os.path.basename(source.rstrip("/\\")) or source)

    @torch.inference_mode()
    def segment(self, rgb: np.ndarray, prompts: Sequence[MaskPrompt], ctx: StageContext | None = None) -> Segmentation:
        """One mask per prompt on `rgb` (H, W, 3) uint8, and the instance-id image they make."""
        ctx = ctx or StageContext()
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"SamSegmenter.segment: rgb should be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}.")
        if not prompts:
            raise ValueError("SamSegmenter.segment: prompts is empty; give at least one MaskPrompt.")
        H, W = rgb.shape[:2]
        for p in prompts:
            validate_prompt(p, H, W)
        pixels, (h, w) = preprocess_image(rgb, self.size, pad=self.kind == "sam", device=self.config.device)
        embeddings = self.model.get_image_embeddings(pixels)
        ctx.progress(0.5, "segmentation: image encoded")
        sx, sy = w / W, h / H
        masks, scores = [], []
        for k, p in enumerate(prompts):
            ctx.check()
            mask, score = self._one(embeddings, p, (sx, sy), (h, w), (H, W))
            masks.append(mask)
            scores.append(score)
            ctx.progress(0.5 + 0.5 * (k + 1) / len(prompts), f"segmentation: {p.name}")
        masks_k = np.stack(masks)
        ids, names = instance_image(masks_k, scores, [p.name for p in prompts])
        return Segmentation(
            masks=masks_k,
            scores=np.asarray(scores, dtype=np.float64),
            names=tuple(p.name for p in prompts),
            instance_masks=ids,
            instance_names=names,
            backend=self.name,
        )

    def _one(self, embeddings, p: MaskPrompt, scale, resized, original) -> tuple[np.ndarray, float]:
        kw = prompt_inputs(p, scale, self.config.device)
        multimask = self.config.multimask and len(p.points) == 1 and p.box is None
        out = self.model(image_embeddings=embeddings, multimask_output=multimask, **kw)
        iou = out.iou_scores[0, 0].float()  # (n_masks,)
        best = int(torch.argmax(iou))
        logits = out.pred_masks[0, 0, best][None, None].float()  # (1, 1, s/4, s/4)
        if self.kind == "sam":
            logits = F.interpolate(logits, size=(self.size, self.size), mode="bilinear", align_corners=False)
            logits = logits[..., : resized[0], : resized[1]]
        logits = F.interpolate(logits, size=original, mode="bilinear", align_corners=False)
        return (logits[0, 0] > self.config.mask_threshold).cpu().numpy(), float(iou[best])
