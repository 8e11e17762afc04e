"""Self-supervised training of the latent world model on CLEAN rollouts of the embedded world only.

The trainer never sees a defect or a label: its data is `pipeline.sim.clean_videos` of the six tasks
on TRAINING world seeds (>= `TRAIN_SEED_MIN` = 10000), disjoint from every seed that the benchmarks and
the tests evaluate on (0-199). Objective per step, on B random windows of C + M frames:

    L = | P(E(v_1..C)) - E_ema(v_C+1..C+M) |_1                    (JEPA: predict the target's latents)
        + w_var * mean_d relu(1 - std_d(E(v)))                      (variance: the latents do not collapse)
        + w_rec * | Dec(E(v_c)) - v_c |^2                           (pixels: small objects stay in the latents)

E_ema follows E with momentum `ema`. Deterministic for a seed (seeded generators, a fixed thread count).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.config import TASKS
from pipeline.plausibility.world_model import (
    Decoder,
    Encoder,
    Predictor,
    WorldModelSpec,
    ema_update,
    module_tensors,
    save_weights,
)
from pipeline.sim import clean_videos, make_world

TRAIN_SEED_MIN = 10000  # training world seeds start here; evaluation seeds (bench, tests) are 0-199


@dataclass(frozen=True)
class TrainConfig:
    """What `train_world_model` does; the defaults make the shipped weights."""

    spec: WorldModelSpec = field(default_factory=WorldModelSpec)
    world_seeds: tuple[int, ...] = tuple(range(10000, 10008))  # per task; every one >= TRAIN_SEED_MIN
    tasks: tuple[str, ...] = TASKS
    rollouts_per_world: int = 2  # clean rollouts rendered per (task, world seed)
    frames: int = 48  # T of each training rollout
    steps: int = 1500
    batch: int = 4  # clips per step
    windows_per_clip: int = 5  # windows of C + M frames per clip (a clip has C + M + 4 frames)
    crop: int = 80  # side of the square crop of the work image a clip is cut to (centred on motion)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 50  # steps of linear learning-rate warm-up before the cosine decay
    ema: float = 0.99  # target encoder momentum
    w_var: float = 1.0
    w_rec: float = 1.0
    seed: int = 0
    threads: int = 1  # torch threads while training (fixed, so the same command gives the same bytes)


@dataclass(frozen=True)
class TrainResult:
    """A finished training: where the weights are, their hash, the loss curve and the time it took."""

    path: Path
    sha256: str
    losses: tuple[float, ...]  # total loss per step
    pred_losses: tuple[float, ...]  # the JEPA prediction term per step
    seconds: float
    render_seconds: float
    windows: int  # rollouts the trainer drew windows from


def training_frames(config: TrainConfig, progress: Callable[[float, str], None] | None = None) -> torch.Tensor:
    """(R, T, 3, H, W) uint8 clean frames at the work size, from `clean_videos` on the training seeds."""
    bad = [s for s in config.world_seeds if s < TRAIN_SEED_MIN]
    if bad:
        raise ValueError(f"train_world_model: world seeds {bad} are below {TRAIN_SEED_MIN}; seeds 0-199 are "
                         "evaluation seeds and never train the model.")
    if not config.world_seeds or not config.tasks:
        raise ValueError("train_world_model: needs at least one task and one world seed.")
    W, H = config.spec.work_size
    out = []
    jobs = [(task, ws) for task in config.tasks for ws in config.world_seeds]
    for j, (task, ws) in enumerate(jobs):
        for video in clean_videos(make_world(task, int(ws)), config.rollouts_per_world, config.frames, seed=int(ws)):
            small = np.stack([cv2.resize(f, (W, H), interpolation=cv2.INTER_AREA) for f in video])
            out.append(torch.from_numpy(small).permute(0, 3, 1, 2).contiguous())
        if progress:
            progress((j + 1) / len(jobs), f"rendered {task} world {ws}")
    return torch.stack(out)


def _sample_clips(frames: torch.Tensor, batch: int, length: int, crop: int, gen: torch.Generator) -> torch.Tensor:
    """(batch, length, 3, crop, crop) float clips of random rollouts, cropped around pixels that move.

    The crop centre is a random pixel whose colour changes between the clip's first and last frame
    (where there is something to predict) with probability 0.8, else any pixel. Only pixels are read.
    """
    R, T, _, H, W = frames.shape
    crop = min(crop, H, W)
    out = []
    for _ in range(batch):
        i = int(torch.randint(R, (1,), generator=gen))
        s = int(torch.randint(0, T - length + 1, (1,), generator=gen))
        clip = frames[i, s : s + length]
        moving = torch.nonzero((clip[-1].int() - clip[0].int()).abs().amax(0) > 24)
        if len(moving) and float(torch.rand((), generator=gen)) < 0.8:
            cy, cx = moving[int(torch.randint(len(moving), (1,), generator=gen))].tolist()
        else:
            cy, cx = int(torch.randint(H, (1,), generator=gen)), int(torch.randint(W, (1,), generator=gen))
        y0 = min(max(cy - crop // 2, 0), H - crop)
        x0 = min(max(cx - crop // 2, 0), W - crop)
        out.append(clip[:, :, y0 : y0 + crop, x0 : x0 + crop])
    return torch.stack(out).float() / 255.0


def _lr(step: int, config: TrainConfig) -> float:
    if step < config.warmup:
        return config.lr * (step + 1) / config.warmup
    t = (step - config.warmup) / max(1, config.steps - config.warmup)
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * t))


def train_world_model(out: Path | str, config: TrainConfig = TrainConfig(),
                      progress: Callable[[float, str], None] | None = None,
                      frames: torch.Tensor | None = None) -> TrainResult:
    """Train the encoder, its EMA target and the predictor on clean rollouts; write the weights file.

    Args:
        out: the weights file to write.
        config: data, sizes and optimisation (`TrainConfig`).
        progress: `progress(fraction, text)`, called while rendering (first 10%) and training.
        frames: (R, T, 3, H, W) uint8 training frames at the work size instead of rendering them
            (what `training_frames(config)` returns).

    Returns:
        `TrainResult` with the file's sha256 and the loss curve.
    """
    spec = config.spec
    C, M = spec.context, spec.predict
    if config.frames < C + M:
        raise ValueError(f"train_world_model: frames T = {config.frames} < C + M = {C + M}.")
    report = progress or (lambda f, t: None)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        t0 = time.perf_counter()
        if frames is None:
            frames = training_frames(config, lambda f, t: report(0.1 * f, t))
        t_render = time.perf_counter() - t0
        torch.manual_seed(config.seed)
        gen = torch.Generator().manual_seed(config.seed)
        enc, pred, dec = Encoder(spec), Predictor(spec), Decoder(spec)
        target = copy.deepcopy(enc)
        for p in target.parameters():
            p.requires_grad_(False)
        params = [*enc.parameters(), *pred.parameters(), *dec.parameters()]
        opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
        R, T = frames.shape[0], frames.shape[1]
        L = min(T, C + M + config.windows_per_clip - 1)  # frames per clip; its windows share their encodings
        n_win = L - (C + M) + 1
        losses, pred_losses = [], []
        for step in range(config.steps):
            for g in opt.param_groups:
                g["lr"] = _lr(step, config)
            clip = _sample_clips(frames, config.batch, L, config.crop, gen)  # (B, L, 3, h, w) in [0, 1]
            B = clip.shape[0]
            px = clip.reshape(B * L, *clip.shape[2:])
            z = enc(px)
            zl = z.reshape(B, L, *z.shape[1:])
            with torch.no_grad():
                zt = target(clip[:, C:].reshape(B * (L - C), *clip.shape[2:])).reshape(B, L - C, *z.shape[1:])
            zc = torch.stack([zl[:, k : k + C] for k in range(n_win)], 1).flatten(0, 1)  # (B*n_win, C, D, h, w)
            zo = torch.stack([zt[:, k : k + M] for k in range(n_win)], 1).flatten(0, 1)
            zp = pred(zc)
            l_pred = (zp - zo).abs().mean()
            flat = z.movedim(1, -1).reshape(-1, z.shape[1])
            l_var = F.relu(1.0 - torch.sqrt(flat.var(dim=0) + 1e-4)).mean()
            l_rec = F.mse_loss(dec(z), px - 0.5)
            loss = l_pred + config.w_var * l_var + config.w_rec * l_rec
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            ema_update(target, enc, config.ema)
            losses.append(float(loss.detach()))
            pred_losses.append(float(l_pred.detach()))
            if step % 10 == 0 or step == config.steps - 1:
                report(0.1 + 0.9 * (step + 1) / config.steps,
                       f"step {step + 1}/{config.steps} loss {losses[-1]:.4f} (predict {pred_losses[-1]:.4f})")
        seconds = time.perf_counter() - t0
        meta = {
            "objective": "L1(P(E(context)), E_ema(future)) + w_var*variance + w_rec*pixels",
            "train": {k: v for k, v in asdict(config).items() if k != "spec"},
            "final_loss": float(np.mean(losses[-20:])),
            "final_pred_loss": float(np.mean(pred_losses[-20:])),
        }
        sha = save_weights(out, spec, module_tensors(enc, target, pred), meta)
    finally:
        torch.set_num_threads(threads)
    return TrainResult(path=Path(out), sha256=sha, losses=tuple(losses), pred_losses=tuple(pred_losses),
                       seconds=seconds, render_seconds=t_render, windows=int(R))
