"""`emboalign-viz gpu-check`: run every real model backend on the embedded tabletop and print throughput.

Where a CUDA GPU is visible it builds the scene (the embedded tabletop's observation and 16
rollouts of 48 frames, offline), then for each backend:

- V-JEPA-2 plausibility (`pipeline.plausibility.vjepa2`): rollouts per second,
- CoTracker3 (`pipeline.tracking.cotracker3`): frames per second,
- Depth Anything V2 (`pipeline.depth.depth_anything`): frames per second (and, with real weights, the
  calibrated depth's error against the simulator's rendered depth),
- Wan image-to-video (`pipeline.rollouts.wan`): seconds per video.

Real weights are used where they are on the machine (flags or each backend's defaults). A GPU
host here reaches no hub, so without them each model is built at its real size with random weights
(V-JEPA-2 ViT-L/16 at 256 px, Depth Anything V2 Small's ViT-S/14, CoTracker3 from its checkout
with `pretrained=False`), or, for Wan, at a reduced size (a Wan2.1-1.3B-sized transformer with the
Wan2.1 VAE, a few steps): every line says which. Without a GPU it prints why and exits 0. Each
backend has a time budget (the total stays under 10 minutes on one H100); one that fails is
reported and the others still run (exit status 1).

`--cpu-smoke` runs the same code paths on CPU with tiny models and a tiny scene (under 20 s).
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from pipeline.core.context import Cancelled, StageContext
from pipeline.core.model_io import WeightsMissing
from pipeline.core.types import Rollout, RolloutSet

PREFIX = "[gpu-check]"
REAL = "real weights"
RANDOM = "random weights, real architecture (throughput and device paths only)"
REDUCED = "random weights, reduced architecture (not the configured model's size)"
TINY = "tiny random model on CPU (code paths only)"

BUDGETS_S = {"vjepa2": 120.0, "cotracker3": 120.0, "depth-anything-v2": 90.0, "wan-i2v": 180.0}
TOTAL_BUDGET_S = 560.0


@dataclass(frozen=True)
class Scene:
    """The embedded tabletop: observation, rollouts, their rendered depth (evaluation only)."""

    observation: Any  # pipeline.core.types.Observation
    rollouts: Any  # pipeline.core.types.RolloutSet
    depth: Callable[[int], np.ndarray]  # rollout index -> (T, H, W) rendered metres
    query_uv: np.ndarray  # (K, 2) keypoints to track: instance centroids


@dataclass(frozen=True)
class CheckResult:
    """One backend's outcome: its status, which weights it ran with, its throughput."""

    backend: str
    status: str  # "ok" | "skip" | "fail"
    weights: str  # REAL | RANDOM | REDUCED | TINY | ""
    throughput: str  # "12.3 rollouts/s" ...
    detail: str
    seconds: float

    def line(self) -> str:
        """The result as one printed line."""
        parts = [f"{PREFIX} {self.backend:<18} {self.status.upper():<4}"]
        if self.throughput:
            parts.append(self.throughput)
        if self.weights:
            parts.append(f"[{self.weights}]")
        if self.detail:
            parts.append(self.detail)
        parts.append(f"({self.seconds:.1f} s)")
        return "  ".join(parts)


class _Budget:
    """A StageContext whose cancel event fires at the deadline, so a backend stops between batches."""

    def __init__(self, seconds: float) -> None:
        self.t0 = time.monotonic()
        self.seconds = seconds
        self.ctx = StageContext()
        self._timer = threading.Timer(seconds, self.ctx.cancel_event.set)
        self._timer.daemon = True
        self._timer.start()

    def left(self) -> float:
        return self.seconds - (time.monotonic() - self.t0)

    def close(self) -> None:
        self._timer.cancel()


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def _free(device: str) -> None:
    gc.collect()
    if device.startswith("cuda"):
        import torch

        torch.cuda.empty_cache()


def _optional(module: str) -> Any | None:
    try:
        return importlib.import_module(module)
    except ImportError:
        return None


# ----------------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------------


def build_scene(n: int = 16, t: int = 48, width: int = 320, height: int = 240) -> Scene:
    """The 'stack' task's observation and n rollouts of t frames, rendered offline."""
    from pipeline.sim import generate_rollouts, make_world, observe, rendered_depth  # heavy: loads open3d

    world = make_world("stack", 0, width, height)
    obs = observe(world)
    videos, private = generate_rollouts(world, n=n, t=t, seed=0)
    rollouts = RolloutSet(
        rollouts=tuple(Rollout(index=i, frames=v, fps=10.0, backend="embedded:sim-rollouts") for i, v in enumerate(videos)),
        backend="embedded:sim-rollouts", seed=0,
    )
    ids = sorted(obs.instance_names)
    uv = []
    for i in ids:
        v, u = np.nonzero(obs.instance_masks == i)
        if len(u):
            uv.append([u.mean(), v.mean()])
    return Scene(observation=obs, rollouts=rollouts, depth=lambda i: rendered_depth(world, private, i),
                 query_uv=np.asarray(uv, dtype=np.float64).reshape(-1, 2))


# ----------------------------------------------------------------------------------------------
# Backends
# ----------------------------------------------------------------------------------------------


def check_vjepa2(scene: Scene, device: str, budget: _Budget, smoke: bool, checkpoint: str | None) -> CheckResult:
    """V-JEPA-2 plausibility: rollouts scored per second."""
    vj = _optional("pipeline.plausibility.vjepa2")
    if vj is None:
        return CheckResult("vjepa2", "skip", "", "", "pipeline.plausibility.vjepa2 is not importable", 0.0)
    import torch
    import transformers

    dtype = "float32" if device == "cpu" else "bfloat16"
    cfg = vj.VJEPA2PlausibilityConfig(device=device, dtype=dtype, batch_size=2 if smoke else 16,
                                      **({"checkpoint": checkpoint} if checkpoint else {}))
    model, weights = None, REAL
    if smoke:
        model, weights = transformers.VJEPA2Model(transformers.VJEPA2Config(
            crop_size=32, patch_size=16, frames_per_clip=8, tubelet_size=2, hidden_size=32, num_attention_heads=4,
            num_hidden_layers=2, mlp_ratio=2.0, pred_hidden_size=32, pred_num_attention_heads=4,
            pred_num_hidden_layers=1, num_pooler_layers=1)), TINY
    else:
        try:
            model = vj.load_vjepa2(cfg)
        except FileNotFoundError:
            with torch.device(device):
                model = transformers.VJEPA2Model(transformers.VJEPA2Config())  # ViT-L/16, 256 px, 24 layers
            weights = RANDOM
    backend = vj.VJEPA2Plausibility(cfg, model=model)
    rs = scene.rollouts
    warm = type(rs)(rollouts=rs.rollouts[:1], backend=rs.backend, seed=rs.seed)
    backend.score(warm, budget.ctx)
    _sync(device)
    t0 = time.monotonic()
    done = 0
    step = 2 if smoke else 4
    while done < rs.count and budget.left() > 0:
        chunk = type(rs)(rollouts=rs.rollouts[done : done + step], backend=rs.backend, seed=rs.seed)
        out = backend.score(chunk, budget.ctx)
        done += chunk.count
    _sync(device)
    dt = time.monotonic() - t0
    T = rs.rollouts[0].frames.shape[0]
    return CheckResult("vjepa2", "ok", weights, f"{done / dt:.2f} rollouts/s",
                       f"{done} rollouts x {T} frames, {len(out.anchors)} anchors each, {backend.name}", dt)


def check_cotracker(scene: Scene, device: str, budget: _Budget, smoke: bool, repo: str | None) -> CheckResult:
    """CoTracker3: frames tracked per second (skipped without a co-tracker checkout)."""
    ct = _optional("pipeline.tracking.cotracker3")
    if ct is None:
        return CheckResult("cotracker3", "skip", "", "", "pipeline.tracking.cotracker3 is not importable", 0.0)
    cfg = ct.CoTrackerConfig.from_env(repo_dir=repo, device=device, license_ack=True)
    try:
        ct.resolve_repo(cfg)
    except ct.CoTrackerUnavailable:
        return CheckResult("cotracker3", "skip", "", "", f"no co-tracker checkout (set {ct.ENV_REPO}); {ct.LICENCE}", 0.0)
    try:
        ct.resolve_checkpoint(cfg, ct.resolve_repo(cfg))
        weights = REAL
    except ct.CoTrackerUnavailable:
        cfg, weights = replace(cfg, random_weights=True), RANDOM
    tracker = ct.CoTracker3(cfg)
    if smoke:
        tracker.model.interp_shape = tracker.model.model.model_resolution = (96, 128)
        weights = TINY if weights == RANDOM else weights
    mask = scene.observation.instance_masks
    tracker.track(scene.rollouts.rollouts[0], scene.query_uv, budget.ctx, support_mask=mask)
    _sync(device)
    t0 = time.monotonic()
    frames = done = 0
    for r in scene.rollouts.rollouts[1 : 2 if smoke else None] or scene.rollouts.rollouts[:1]:
        if budget.left() <= 0:
            break
        tracker.track(r, scene.query_uv, budget.ctx, support_mask=mask)
        frames += r.frames.shape[0]
        done += 1
    _sync(device)
    dt = time.monotonic() - t0
    return CheckResult("cotracker3", "ok", weights, f"{frames / dt:.1f} frames/s",
                       f"{done} rollouts, {len(scene.query_uv)} keypoints + support grid {cfg.grid_size}x{cfg.grid_size}, "
                       f"{tracker.name}; {ct.LICENCE}", dt)


def check_depth(scene: Scene, device: str, budget: _Budget, smoke: bool, checkpoint: str | None) -> CheckResult:
    """Depth Anything V2: frames per second end to end and model only (and its error with real weights)."""
    da = _optional("pipeline.depth.depth_anything")
    if da is None:
        return CheckResult("depth-anything-v2", "skip", "", "", "pipeline.depth.depth_anything is not importable", 0.0)
    import torch
    import transformers

    dtype = "float32" if device == "cpu" else "float16"
    cfg = da.DepthAnythingConfig(device=device, dtype=dtype, batch_size=4 if smoke else 16,
                                 input_size=28 if smoke else 518, **({"checkpoint": checkpoint} if checkpoint else {}))
    weights = REAL
    backend = da.DepthAnythingV2Depth(cfg)
    if smoke:
        bb = transformers.Dinov2Config(image_size=56, patch_size=14, hidden_size=32, num_hidden_layers=4,
                                       num_attention_heads=2, intermediate_size=64, out_indices=[1, 2, 3, 4],
                                       reshape_hidden_states=False)
        model = transformers.DepthAnythingForDepthEstimation(transformers.DepthAnythingConfig(
            backbone_config=bb, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 64],
            fusion_hidden_size=16, head_hidden_size=8))
        backend, weights = da.DepthAnythingV2Depth(cfg, model=model.to(dtype=torch.float32)), TINY
    else:
        try:
            backend.load()
        except WeightsMissing:
            with torch.device(device):
                model = transformers.DepthAnythingForDepthEstimation(transformers.DepthAnythingConfig())  # ViT-S/14
            backend, weights = da.DepthAnythingV2Depth(cfg, model=model.to(dtype=torch.float16)), RANDOM
    obs = scene.observation
    static = obs.instance_masks == 0
    backend.predict(scene.rollouts.rollouts[0].frames[:2])
    _sync(device)
    t_model = time.monotonic()
    backend.predict(scene.rollouts.rollouts[0].frames, budget.ctx)
    _sync(device)
    model_fps = scene.rollouts.rollouts[0].frames.shape[0] / (time.monotonic() - t_model)
    t0 = time.monotonic()
    frames = 0
    errors = []
    for r in scene.rollouts.rollouts[: 2 if smoke else None]:
        if budget.left() <= 0:
            break
        depth = backend.estimate(r, budget.ctx, reference_depth=obs.depth, static_mask=static)
        frames += r.frames.shape[0]
        if weights == REAL:
            gt = scene.depth(r.index)
            ok = (gt > 0) & (depth > 0)
            errors.append(float(np.median(np.abs(depth[ok] - gt[ok]) / gt[ok])))
    _sync(device)
    dt = time.monotonic() - t0
    h, w = da.da_input_size(*obs.rgb.shape[:2], cfg.input_size)
    detail = f"{frames} frames at {w}x{h} input, tied + calibrated to the observation"
    if errors:
        detail += f"; median AbsRel vs simulator depth {np.median(errors):.3f}"
    return CheckResult("depth-anything-v2", "ok", weights,
                       f"{frames / dt:.1f} frames/s end to end ({model_fps:.1f} frames/s model only)", detail, dt)


def check_wan(scene: Scene, device: str, budget: _Budget, smoke: bool, model_id: str | None) -> CheckResult:
    """Wan image-to-video: seconds per generated video."""
    vg = _optional("pipeline.rollouts.wan")
    if vg is None or _optional("diffusers") is None:
        return CheckResult("wan-i2v", "skip", "", "", "pipeline.rollouts.wan or diffusers is not importable", 0.0)
    steps = 2 if smoke else 4
    cfg = vg.WanI2VConfig(device=device, dtype="float32" if device == "cpu" else "bfloat16", steps=steps,
                          max_area=32 * 32 if smoke else 480 * 832, max_sequence_length=16 if smoke else 512,
                          num_frames=5 if smoke else 33, **({"model_id": model_id} if model_id else {}))
    weights = REAL
    gen = vg.WanI2VGenerator(cfg)
    if smoke:
        gen, weights = vg.WanI2VGenerator(replace(cfg, model_id="random:tiny"), pipeline=_random_wan(device, tiny=True)), TINY
    else:
        try:
            gen.load()
        except (WeightsMissing, ImportError):
            cfg = replace(cfg, model_id="random:wan2.1-1.3B-sized", native_fps=16.0)
            gen, weights = vg.WanI2VGenerator(cfg, pipeline=_random_wan(device, tiny=False)), REDUCED
    _sync(device)
    t0 = time.monotonic()
    out = gen.generate(scene.observation, n=1, t=scene.rollouts.rollouts[0].frames.shape[0], seed=0, ctx=budget.ctx)
    _sync(device)
    dt = time.monotonic() - t0
    H, W = scene.observation.rgb.shape[:2]
    h, w = vg.generation_size(H, W, cfg, gen.spatial_multiple())
    return CheckResult("wan-i2v", "ok", weights, f"{dt:.1f} s/video at {steps} steps (~{dt / steps:.2f} s/step)",
                       f"{out.count} video, {cfg.num_frames} frames at {w}x{h}; {gen.name}", dt)


def _random_wan(device: str, tiny: bool) -> Any:
    """A random-weight WanImageToVideoPipeline: tiny (CPU smoke) or Wan2.1-1.3B-sized on the GPU."""
    import diffusers
    import torch
    import transformers
    from tokenizers import Tokenizer, models, pre_tokenizers  # optional: installed with transformers

    chars = "abcdefghijklmnopqrstuvwxyz0123456789 ,.'"
    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, **{c: i + 3 for i, c in enumerate(chars)}}
    tk = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Split("", "isolated")
    tok = transformers.PreTrainedTokenizerFast(tokenizer_object=tk, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    text_dim = 32 if tiny else 4096
    dtype = torch.float32 if tiny else torch.bfloat16
    with torch.device(device):
        te = transformers.UMT5EncoderModel(transformers.UMT5Config(
            vocab_size=len(vocab), d_model=text_dim, d_kv=8 if tiny else 64, d_ff=64, num_layers=1, num_heads=4,
            relative_attention_num_buckets=8))
        if tiny:
            vae = diffusers.AutoencoderKLWan(base_dim=3, z_dim=16, dim_mult=[1, 1, 1, 1], num_res_blocks=1,
                                             temperal_downsample=[False, True, True])
            dit = diffusers.WanTransformer3DModel(
                patch_size=(1, 2, 2), num_attention_heads=2, attention_head_dim=12, in_channels=36, out_channels=16,
                text_dim=text_dim, freq_dim=256, ffn_dim=32, num_layers=2, cross_attn_norm=True,
                qk_norm="rms_norm_across_heads", rope_max_seq_len=32)
        else:
            vae = diffusers.AutoencoderKLWan()  # the Wan2.1 VAE's architecture
            dit = diffusers.WanTransformer3DModel(  # Wan2.1-1.3B's sizes, image-conditioned by channel concat
                patch_size=(1, 2, 2), num_attention_heads=12, attention_head_dim=128, in_channels=36, out_channels=16,
                text_dim=text_dim, freq_dim=256, ffn_dim=8960, num_layers=30, cross_attn_norm=True,
                qk_norm="rms_norm_across_heads", eps=1e-6)
    if not tiny:
        te.to(dtype)
        dit.to(dtype)
        for name, module in dit.named_modules():  # what diffusers' from_pretrained keeps in fp32
            if any(k in name.split(".") for k in dit._keep_in_fp32_modules or ()):
                module.to(torch.float32)
    pipe = diffusers.WanImageToVideoPipeline(
        tokenizer=tok, text_encoder=te.eval(), vae=vae.eval(), transformer=dit.eval(),
        scheduler=diffusers.FlowMatchEulerDiscreteScheduler(shift=5.0), image_processor=None, image_encoder=None,
    )
    pipe.set_progress_bar_config(disable=True)
    return pipe


CHECKS: dict[str, Callable[..., CheckResult]] = {
    "vjepa2": check_vjepa2,
    "cotracker3": check_cotracker,
    "depth-anything-v2": check_depth,
    "wan-i2v": check_wan,
}


# ----------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------


def run_checks(
    *,
    cpu_smoke: bool = False,
    only: tuple[str, ...] = tuple(CHECKS),
    weights: dict[str, str | None] | None = None,
    total_budget_s: float = TOTAL_BUDGET_S,
    out: Callable[[str], None] = print,
) -> list[CheckResult] | None:
    """Run the checks; None when there is no GPU (and not `cpu_smoke`). Every line goes to `out`."""
    t_start = time.monotonic()
    torch = _optional("torch")
    if torch is None:
        out(f"{PREFIX} torch is not installed: nothing to check (pip install 'emboalign-viz[models]').")
        return None
    if not cpu_smoke and not torch.cuda.is_available():
        out(f"{PREFIX} no CUDA GPU visible (torch {torch.__version__}, torch.cuda.is_available() is False): "
            "skipping every backend. Run on a GPU host, or pass --cpu-smoke for the CPU code paths.")
        return None
    device = "cpu" if cpu_smoke else "cuda"
    weights = weights or {}
    if cpu_smoke:
        torch.manual_seed(0)
        out(f"{PREFIX} CPU smoke run: tiny random models on a tiny scene; the numbers say nothing about a GPU.")
    else:
        out(f"{PREFIX} {torch.cuda.get_device_name(0)}, torch {torch.__version__}, CUDA {torch.version.cuda}")
    t0 = time.monotonic()
    scene = build_scene(n=2, t=16, width=64, height=48) if cpu_smoke else build_scene()
    out(f"{PREFIX} scene: embedded tabletop 'stack', {scene.rollouts.count} rollouts x "
        f"{scene.rollouts.rollouts[0].frames.shape[0]} frames at {scene.observation.rgb.shape[1]}x"
        f"{scene.observation.rgb.shape[0]} ({time.monotonic() - t0:.1f} s)")
    results = []
    for name in only:
        left = total_budget_s - (time.monotonic() - t_start)
        if left < 10:
            r = CheckResult(name, "skip", "", "", "total time budget spent", 0.0)
        else:
            budget = _Budget(min(BUDGETS_S[name], left))
            t1 = time.monotonic()
            try:
                r = CHECKS[name](scene, device, budget, cpu_smoke, weights.get(name))
            except Exception as e:  # one backend failing must not hide the others' numbers
                status = "skip" if isinstance(e, Cancelled) else "fail"
                why = f"stopped at its {budget.seconds:.0f} s budget" if status == "skip" else f"{type(e).__name__}: {e}"
                r = CheckResult(name, status, "", "", why.splitlines()[0][:300], time.monotonic() - t1)
            finally:
                budget.close()
                _free(device)
        results.append(r)
        out(r.line())
    failed = sum(r.status == "fail" for r in results)
    out(f"{PREFIX} done in {time.monotonic() - t_start:.1f} s: {sum(r.status == 'ok' for r in results)} ok, "
        f"{sum(r.status == 'skip' for r in results)} skipped, {failed} failed")
    return results


def build_parser() -> argparse.ArgumentParser:
    """The options of `emboalign-viz gpu-check`."""
    p = argparse.ArgumentParser(prog="emboalign-viz gpu-check", description=__doc__.split("\n\n")[0])
    p.add_argument("--cpu-smoke", action="store_true", help="run tiny random models on CPU (code paths only)")
    p.add_argument("--only", nargs="+", choices=list(CHECKS), default=list(CHECKS), help="backends to check")
    p.add_argument("--vjepa2", help="V-JEPA-2 checkpoint folder or cached hub id")
    p.add_argument("--cotracker-repo", help="co-tracker checkout (else $EMBOALIGN_COTRACKER_REPO / torch hub dir)")
    p.add_argument("--depth", help="Depth Anything V2 checkpoint folder or cached hub id")
    p.add_argument("--wan", help="Wan I2V diffusers folder or cached hub id")
    p.add_argument("--budget-s", type=float, default=TOTAL_BUDGET_S, help="total time budget, seconds")
    return p


def main(argv: list[str] | None = None) -> int:
    """Exit status 0 when nothing failed (also when there is no GPU), 1 when a backend failed."""
    args = build_parser().parse_args(argv)
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    results = run_checks(
        cpu_smoke=args.cpu_smoke, only=tuple(args.only), total_budget_s=args.budget_s,
        weights={"vjepa2": args.vjepa2, "cotracker3": args.cotracker_repo, "depth-anything-v2": args.depth,
                 "wan-i2v": args.wan},
        out=lambda s: print(s, flush=True),
    )
    return 1 if results and any(r.status == "fail" for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
