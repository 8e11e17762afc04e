"""V-JEPA-2 plausibility backend for s_vis (paper Eq. 3) through transformers' `VJEPA2Model`.

For each anchor s (the last context frame, the same anchors as the embedded backend) the clip
v_{s-C+1 .. s+M} is cut from the rollout;

- the context encoder sees ONLY the C context frames (`model.encoder` on those frames alone: the
  HF `VJEPA2Model.forward` encodes the full clip and gathers the context afterwards, which lets
  the context attend to the frames it is asked to predict),
- the predictor forecasts the tokens of the M target frames from them (one context mask and one
  target mask per call, index tensors),
- the targets are the encoder's output on the full clip at the target tokens, layer-normed as in
  V-JEPA training,
- the anchor's discrepancy is the mean over target tokens of 1 - cos (`eq3.patch_discrepancy`, as
  the embedded backend's with top_k=None), and
  s_vis is the mean over anchors.

Preprocessing is torch only (no torchvision): short side resized to int(crop * 256 / 224),
centre crop to the model's `crop_size`, ImageNet mean / std, the same settings as
`VJEPA2VideoProcessor`.

How to pick it: `plausibility_backend("vjepa2", checkpoint=..., device="cuda", dtype="bfloat16")`
(or the name "vjepa2:<checkpoint or local path>"); `plausibility_backend("embedded")` gives the
CPU stand-in, the latent world model of `pipeline.plausibility.latent_world`. The weights are never downloaded by the pipeline: fetch
them on a machine with network (`huggingface-cli download facebook/vjepa2-vitl-fpc64-256`), then
copy the Hugging Face cache (or pass `cache_dir`) or pass the local folder as `checkpoint`.
transformers comes with the optional extra: `pip install 'emboalign-viz[models]'`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import Plausibility, RolloutSet
from pipeline.plausibility.embedded import EmbeddedPlausibility, EmbeddedPlausibilityConfig
from pipeline.plausibility.latent_world import LatentWorldConfig, LatentWorldModel
from pipeline.plausibility.eq3 import PlausibilityBackend, common_length, patch_discrepancy
from pipeline.plausibility.eq3 import anchor_indices as _anchor_indices

DEFAULT_CHECKPOINT = "facebook/vjepa2-vitl-fpc64-256"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


@dataclass(frozen=True)
class VJEPA2PlausibilityConfig:
    """The V-JEPA-2 Eq. 3 backend: which weights, where they run, and the sliding window."""

    checkpoint: str = DEFAULT_CHECKPOINT  # hub id (read from the local HF cache) or a local folder
    local_files_only: bool = True  # never reach the hub from the pipeline
    cache_dir: str | None = None  # HF cache to read hub ids from (None: the default cache)
    device: str = "cpu"  # "cpu", "cuda", "cuda:1", ...
    dtype: str = "float32"  # "float32" | "bfloat16" | "float16" (float16 on CUDA only)
    batch_size: int = 8  # clips (rollout x anchor) per forward pass
    context: int = PipelineConfig.plausibility_context  # C context frames per anchor
    predict: int = PipelineConfig.plausibility_predict  # M predicted frames per anchor
    stride: int = EmbeddedPlausibilityConfig.stride  # frames between anchors
    layernorm_target: bool = True  # layer-norm the target features (V-JEPA's target normalisation)


def _transformers() -> Any:
    try:
        import transformers
    except ImportError as e:
        raise ImportError(
            "The V-JEPA-2 backend needs transformers: pip install 'emboalign-viz[models]'."
        ) from e
    return transformers


def _hub_id(checkpoint: str) -> str:
    """`checkpoint` when it reads as a hub id ("owner/name"), else the default checkpoint."""
    parts = checkpoint.split("/")
    looks_like_id = len(parts) == 2 and all(parts) and not os.path.exists(checkpoint) and not checkpoint.startswith(".")
    return checkpoint if looks_like_id else DEFAULT_CHECKPOINT


def load_vjepa2(config: VJEPA2PlausibilityConfig) -> torch.nn.Module:
    """Load `VJEPA2Model` from `config.checkpoint` (local folder or cached hub id), never downloading.

    Raises:
        FileNotFoundError: the weights are not on this machine; the message says how to get them.
    """
    transformers = _transformers()
    try:
        return transformers.VJEPA2Model.from_pretrained(
            config.checkpoint, local_files_only=config.local_files_only, cache_dir=config.cache_dir
        )
    except OSError as e:
        raise FileNotFoundError(
            f"V-JEPA-2 weights {config.checkpoint!r} were not found on this machine "
            f"(local_files_only={config.local_files_only}, cache_dir={config.cache_dir!r}). "
            f"On a machine with network run `huggingface-cli download {_hub_id(config.checkpoint)}` "
            "(or `hf download ...`), then copy its Hugging Face cache (~/.cache/huggingface/hub) here "
            "or pass cache_dir, or pass the downloaded folder as checkpoint. "
            f"Cause: {e}"
        ) from e


def preprocess_video(
    frames: np.ndarray | torch.Tensor, crop: int, tubelet_size: int = 1, device: str | torch.device = "cpu"
) -> torch.Tensor:
    """(T, H, W, 3) uint8 frames -> (T', 3, crop, crop) float32 model input, T' a multiple of tubelet_size.

    Short side resized (bilinear, antialiased) to int(crop * 256 / 224), centre crop, ImageNet
    mean / std. When T is not a multiple of `tubelet_size`, the last frame is repeated.
    """
    x = torch.as_tensor(np.asarray(frames) if not isinstance(frames, torch.Tensor) else frames)
    if x.ndim != 4 or x.shape[-1] != 3 or x.dtype != torch.uint8:
        raise ValueError(f"preprocess_video: frames should be (T, H, W, 3) uint8, got {tuple(x.shape)} {x.dtype}.")
    if x.shape[0] == 0:
        raise ValueError("preprocess_video: frames is empty; expected at least one frame.")
    x = x.to(device).permute(0, 3, 1, 2).float().div_(255.0)
    short = int(crop * 256 / 224)
    h, w = x.shape[-2:]
    s = short / min(h, w)
    x = F.interpolate(x, size=(max(crop, round(h * s)), max(crop, round(w * s))), mode="bilinear",
                      antialias=True, align_corners=False)
    h, w = x.shape[-2:]
    top, left = (h - crop) // 2, (w - crop) // 2
    x = x[..., top : top + crop, left : left + crop]
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    x = (x - mean) / std
    pad = (-x.shape[0]) % max(1, int(tubelet_size))
    if pad:
        x = torch.cat([x, x[-1:].expand(pad, -1, -1, -1)], dim=0)
    return x


def anchor_indices(num_frames: int, context: int, predict: int, stride: int) -> np.ndarray:
    """(S,) anchors (last context frame, 0-based) of a T-frame rollout: `pipeline.plausibility.eq3.anchor_indices`."""
    return _anchor_indices(num_frames, context, predict, stride, who="VJEPA2Plausibility")


def anchor_discrepancy(z_pred: torch.Tensor, z_target: torch.Tensor, layernorm_target: bool = True) -> np.ndarray:
    """Eq. 3 summand of a batch of anchors: mean over target tokens of 1 - cos -> (B,) float64.

    Args:
        z_pred: (B, n, D) predicted target tokens.
        z_target: (B, n, D) encoder tokens of the full clip at the target positions.
        layernorm_target: layer-norm z_target over D first (no affine), as V-JEPA does.
    """
    if z_pred.ndim != 3 or z_pred.shape != z_target.shape:
        raise ValueError(
            f"anchor_discrepancy: z_pred and z_target should both be (B, n, D), got {tuple(z_pred.shape)} "
            f"and {tuple(z_target.shape)}."
        )
    t = z_target.float()
    if layernorm_target:
        t = F.layer_norm(t, (t.shape[-1],))
    return patch_discrepancy(z_pred.float().cpu(), t.cpu())  # the mean over target tokens


class VJEPA2Plausibility:
    """Eq. 3 with V-JEPA-2's encoder and predictor (transformers `VJEPA2Model`).

    The model is loaded from `config.checkpoint` (never downloaded) unless one is passed in; a passed
    model is moved to `config.device` / `config.dtype` and put in eval mode.
    """

    def __init__(self, config: VJEPA2PlausibilityConfig = VJEPA2PlausibilityConfig(), model: torch.nn.Module | None = None):
        if config.dtype not in DTYPES:
            raise ValueError(f"VJEPA2PlausibilityConfig.dtype: expected one of {', '.join(DTYPES)}, got {config.dtype!r}.")
        if config.batch_size < 1:
            raise ValueError(f"VJEPA2PlausibilityConfig.batch_size: should be >= 1, got {config.batch_size}.")
        if config.stride < 1:
            raise ValueError(f"VJEPA2PlausibilityConfig.stride: should be >= 1, got {config.stride}.")
        self.config = config
        if model is None:
            model = load_vjepa2(config)
            source = config.checkpoint
        else:
            source = str(getattr(model.config, "_name_or_path", "") or "in-memory")
        self.model = model.to(device=config.device, dtype=DTYPES[config.dtype]).eval()
        mc = self.model.config
        self.crop = int(mc.crop_size)
        self.tubelet = int(mc.tubelet_size)
        self.tokens_per_tubelet = (self.crop // int(mc.patch_size)) ** 2
        for field_name, frames in (("context", config.context), ("predict", config.predict)):
            if frames < self.tubelet or frames % self.tubelet:
                raise ValueError(
                    f"VJEPA2PlausibilityConfig.{field_name}: should be a positive multiple of the model's "
                    f"tubelet_size = {self.tubelet} (tokens span {self.tubelet} frames), got {frames}."
                )
        self.name = "vjepa2:" + (os.path.basename(source.rstrip("/\\")) or source)

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "VJEPA2Plausibility":
        """`--plausibility vjepa2[:CHECKPOINT]`: C and M from the trial's config; loads the model now."""
        options = {"checkpoint": arg} if arg else {}
        return cls(VJEPA2PlausibilityConfig(device=device, context=config.plausibility_context,
                                            predict=config.plausibility_predict, **options))

    def anchors(self, num_frames: int) -> np.ndarray:
        """(S,) anchor frame indices s (the last context frame, 0-based) for a rollout of T frames."""
        return anchor_indices(num_frames, self.config.context, self.config.predict, self.config.stride)

    def preprocess(self, frames: np.ndarray) -> torch.Tensor:
        """(T, H, W, 3) uint8 -> (T', 3, crop, crop) model input on the device, in the model's dtype."""
        x = preprocess_video(frames, self.crop, self.tubelet, device=self.config.device)
        return x.to(DTYPES[self.config.dtype])

    def _masks(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        n_ctx = self.config.context // self.tubelet * self.tokens_per_tubelet
        n_all = (self.config.context + self.config.predict) // self.tubelet * self.tokens_per_tubelet
        dev = self.config.device
        ctx_idx = torch.arange(n_ctx, device=dev).unsqueeze(0).expand(batch, -1)
        tgt_idx = torch.arange(n_ctx, n_all, device=dev).unsqueeze(0).expand(batch, -1)
        return ctx_idx, tgt_idx

    @torch.inference_mode()
    def encode_context(self, clips: torch.Tensor) -> torch.Tensor:
        """Context tokens (B, n_ctx, D) of (B, C + M, 3, crop, crop) clips: the encoder sees the C context frames only."""
        return self.model.encoder(pixel_values_videos=clips[:, : self.config.context]).last_hidden_state

    @torch.inference_mode()
    def latents(self, clips: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predicted and observed target tokens, each (B, n_tgt, D), of (B, C + M, 3, crop, crop) clips.

        The observed tokens are the raw encoder output (not yet layer-normed).
        """
        C, M = self.config.context, self.config.predict
        if clips.ndim != 5 or clips.shape[1] != C + M or tuple(clips.shape[-3:]) != (3, self.crop, self.crop):
            raise ValueError(
                f"VJEPA2Plausibility.latents: clips should be (B, C + M = {C + M}, 3, {self.crop}, {self.crop}), "
                f"got {tuple(clips.shape)}."
            )
        ctx_idx, tgt_idx = self._masks(clips.shape[0])
        ctx_states = self.encode_context(clips)
        full = self.model.encoder(pixel_values_videos=clips).last_hidden_state
        pred = self.model.predictor(
            encoder_hidden_states=ctx_states, context_mask=[ctx_idx], target_mask=[tgt_idx]
        ).last_hidden_state
        return pred, full[:, ctx_idx.shape[1] :]

    @torch.inference_mode()
    def score(self, rollouts: RolloutSet, ctx: StageContext | None = None) -> Plausibility:
        """s_vis of every rollout (lower is more plausible), with the per-anchor discrepancies."""
        ctx = ctx or StageContext()
        T = common_length(rollouts, "VJEPA2Plausibility.score")
        anchors = self.anchors(T)
        C, M = self.config.context, self.config.predict
        videos = []
        for n, r in enumerate(rollouts.rollouts):
            ctx.check()
            videos.append(self.preprocess(r.frames))
            ctx.progress(0.1 * (n + 1) / rollouts.count, f"plausibility: preprocessed rollout {n + 1}/{rollouts.count}")
        pairs = [(n, j) for n in range(rollouts.count) for j in range(len(anchors))]
        per_anchor = np.zeros((rollouts.count, len(anchors)))
        bs = self.config.batch_size
        for start in range(0, len(pairs), bs):
            ctx.check()
            chunk = pairs[start : start + bs]
            clips = torch.stack([videos[n][anchors[j] - C + 1 : anchors[j] + M + 1] for n, j in chunk])
            pred, target = self.latents(clips)
            d = anchor_discrepancy(pred, target, self.config.layernorm_target)
            for (n, j), v in zip(chunk, d):
                per_anchor[n, j] = v
            done = min(start + bs, len(pairs))
            ctx.progress(0.1 + 0.9 * done / len(pairs), f"plausibility: {done}/{len(pairs)} anchors (V-JEPA-2)")
        return Plausibility(
            s_vis=per_anchor.mean(axis=1),
            per_anchor=per_anchor,
            anchors=anchors,
            context=C,
            predict=M,
            backend=self.name,
        )


_NAMES = ("embedded", "fixed-features", "vjepa2")


def plausibility_backend(name: str, **options: Any) -> PlausibilityBackend:
    """Build the plausibility backend called `name` with its config fields as keyword options.

    Names: "embedded" (the latent world model, LatentWorldConfig fields), "fixed-features" (the former
    stand-in, EmbeddedPlausibilityConfig fields), "vjepa2" (VJEPA2PlausibilityConfig
    fields, plus `model=` for an already built VJEPA2Model) or "vjepa2:<checkpoint>" (the same, with
    the checkpoint given in the name).
    """
    kind, _, checkpoint = name.partition(":")
    if kind == "embedded" and not checkpoint:
        return LatentWorldModel(LatentWorldConfig(**options))
    if kind == "fixed-features" and not checkpoint:
        return EmbeddedPlausibility(EmbeddedPlausibilityConfig(**options))
    if kind == "vjepa2":
        model = options.pop("model", None)
        if checkpoint:
            options["checkpoint"] = checkpoint
        return VJEPA2Plausibility(VJEPA2PlausibilityConfig(**options), model=model)
    raise ValueError(
        f"plausibility_backend: unknown backend {name!r}; expected one of {', '.join(_NAMES)} or 'vjepa2:<checkpoint>'."
    )
