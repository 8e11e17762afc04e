"""CoTracker3 (Karaev et al., Meta AI) as the tracking stage's real backend (paper Sec. III-B, step (i)).

Licence: CoTracker's code and weights are released under **CC BY-NC 4.0, non-commercial use
only**. Nothing of it ships with this project: it is loaded at run time from a checkout of
facebookresearch/co-tracker (or torch hub's cache of one) that the user obtained, and enabling it
logs the licence once per process.

CoTracker3 is neither on PyPI nor in transformers. On a machine with network::

    git clone https://github.com/facebookresearch/co-tracker
    mkdir -p co-tracker/checkpoints && cd co-tracker/checkpoints
    wget https://huggingface.co/facebook/cotracker3/resolve/main/scaled_offline.pth

then pass `--cotracker-repo PATH/co-tracker` or set `EMBOALIGN_COTRACKER_REPO`. The model is built
with `torch.hub.load(repo, "cotracker3_offline", source="local", pretrained=False)` (nothing is
downloaded) and the checkpoint's state dict is loaded into it.

The adapter tracks the keypoints as queries `(t=0, x, y)` together with support points: a regular
grid over the image kept where the instance masks are (what CoTracker does with `segm_mask` for its
grid), which are tracked jointly and dropped from the output. Visibility comes from the model
(thresholded by its predictor); a point outside the image is not visible. CoTracker has no
forward-backward check, so `Track2D.fb_error` is nan after frame 0.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import Rollout, Track2D

log = logging.getLogger(__name__)

ENV_REPO = "EMBOALIGN_COTRACKER_REPO"
ENV_CHECKPOINT = "EMBOALIGN_COTRACKER_CHECKPOINT"
HUB_REPO_DIRNAME = "facebookresearch_co-tracker_main"  # what torch.hub.load("facebookresearch/co-tracker", ...) caches
LICENCE = "CC BY-NC 4.0 (non-commercial use only)"
LICENCE_NOTE = f"CoTracker3 by Meta AI, licence {LICENCE}"
CHECKPOINT_FILES = {"offline": "scaled_offline.pth", "online": "scaled_online.pth"}
HUB_ENTRYPOINTS = {"offline": "cotracker3_offline", "online": "cotracker3_online"}
WEIGHTS_URL = "https://huggingface.co/facebook/cotracker3/resolve/main/{file}"

_licence_logged = False


class CoTrackerUnavailable(RuntimeError):
    """No CoTracker checkout or checkpoint where the config points; the message says how to get one."""


def how_to_obtain(variant: str = "offline") -> str:
    """Instructions for installing CoTracker3 on a machine without network access."""
    file = CHECKPOINT_FILES.get(variant, CHECKPOINT_FILES["offline"])
    return (
        "CoTracker3 is not on PyPI and not in transformers. On a machine with network access run\n"
        "  git clone https://github.com/facebookresearch/co-tracker\n"
        f"  mkdir -p co-tracker/checkpoints && wget -P co-tracker/checkpoints {WEIGHTS_URL.format(file=file)}\n"
        f"copy the co-tracker folder here, and pass --cotracker-repo PATH/co-tracker or set {ENV_REPO}=PATH/co-tracker "
        f"(a torch hub cache directory holding {HUB_REPO_DIRNAME} works too). The checkpoint is looked up in "
        f"<repo>/checkpoints/{file} and <hub dir>/checkpoints/{file} unless --cotracker-checkpoint or "
        f"{ENV_CHECKPOINT} names it. CoTracker's licence is {LICENCE}."
    )


@dataclass(frozen=True)
class CoTrackerConfig:
    """Where CoTracker3 is and how to run it. `from_env` fills the paths from flags or the environment."""

    repo_dir: str | None = None  # a co-tracker checkout (holds hubconf.py) or a torch hub dir; None: torch.hub.get_dir()
    checkpoint: str | None = None  # scaled_offline.pth / scaled_online.pth; None: looked up next to the repo
    variant: str = "offline"  # "offline" (whole video at once) | "online" (sliding windows)
    device: str = "cpu"  # e.g. "cuda"
    grid_size: int = 20  # support grid of grid_size x grid_size over the image, kept on the instance masks; 0: none
    license_ack: bool = False  # the user has read the CC BY-NC 4.0 terms (logged at info instead of warning)
    random_weights: bool = False  # no checkpoint: run with random weights (device and throughput checks
    # only); the backend name then ends in ":random-weights"
    visibility_threshold: float = 0.5  # for a model that returns visibility scores instead of booleans

    def __post_init__(self) -> None:
        if self.variant not in HUB_ENTRYPOINTS:
            raise ValueError(f"CoTrackerConfig.variant: expected one of {sorted(HUB_ENTRYPOINTS)}, got {self.variant!r}")
        if self.grid_size < 0:
            raise ValueError(f"CoTrackerConfig.grid_size: expected >= 0, got {self.grid_size}")

    @classmethod
    def from_env(
        cls,
        *,
        repo_dir: str | None = None,
        checkpoint: str | None = None,
        variant: str = "offline",
        device: str = "cpu",
        license_ack: bool = False,
        environ: Mapping[str, str] | None = None,
    ) -> "CoTrackerConfig":
        """Paths from the arguments (flags), else `EMBOALIGN_COTRACKER_REPO` / `EMBOALIGN_COTRACKER_CHECKPOINT`."""
        env = os.environ if environ is None else environ
        return cls(repo_dir=repo_dir or env.get(ENV_REPO) or None,
                   checkpoint=checkpoint or env.get(ENV_CHECKPOINT) or None,
                   variant=variant, device=device, license_ack=license_ack)


def _hub_dir() -> Path:
    import torch

    return Path(torch.hub.get_dir())


def resolve_repo(config: CoTrackerConfig) -> Path:
    """The co-tracker checkout to load: `repo_dir` itself, or the hub cache's copy inside it.

    Raises:
        CoTrackerUnavailable: neither holds hubconf.py.
    """
    given = config.repo_dir
    base = Path(given).expanduser() if given else _hub_dir()
    for cand in (base, base / HUB_REPO_DIRNAME):
        if (cand / "hubconf.py").is_file():
            return cand
    where = f"repo_dir {str(base)!r}" if given else f"torch hub dir {str(base)!r} (no repo_dir and no {ENV_REPO} set)"
    raise CoTrackerUnavailable(f"CoTracker3: no co-tracker checkout at {where}: expected hubconf.py there or in "
                               f"{HUB_REPO_DIRNAME}/.\n" + how_to_obtain(config.variant))


def resolve_checkpoint(config: CoTrackerConfig, repo: Path) -> Path | None:
    """The checkpoint file, or None when `random_weights` is set and none is found.

    Raises:
        CoTrackerUnavailable: no checkpoint (and random weights were not asked for).
    """
    file = CHECKPOINT_FILES[config.variant]
    if config.checkpoint:
        path = Path(config.checkpoint).expanduser()
        if path.is_file():
            return path
        raise CoTrackerUnavailable(f"CoTracker3: checkpoint {str(path)!r} does not exist.\n" + how_to_obtain(config.variant))
    cands = [repo / "checkpoints" / file, repo.parent / "checkpoints" / file, _hub_dir() / "checkpoints" / file]
    for c in cands:
        if c.is_file():
            return c
    if config.random_weights:
        return None
    raise CoTrackerUnavailable(f"CoTracker3: no {file} in {', '.join(str(c.parent) for c in dict.fromkeys(cands))}.\n"
                               + how_to_obtain(config.variant))


def load_cotracker(config: CoTrackerConfig) -> tuple[Any, Path | None]:
    """Build the hub predictor from the local checkout and load the checkpoint (nothing is downloaded).

    Returns:
        (the predictor on `config.device` in eval mode, the checkpoint loaded or None for random weights).
    """
    import torch

    repo = resolve_repo(config)
    ckpt = resolve_checkpoint(config, repo)
    try:
        model = torch.hub.load(str(repo), HUB_ENTRYPOINTS[config.variant], source="local", pretrained=False)
    except Exception as e:  # an incomplete or incompatible checkout
        raise CoTrackerUnavailable(f"CoTracker3: torch.hub.load({str(repo)!r}, {HUB_ENTRYPOINTS[config.variant]!r}, "
                                   f"source='local') failed: {type(e).__name__}: {e}\n" + how_to_obtain(config.variant)) from e
    if ckpt is not None:
        state = torch.load(str(ckpt), map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
            state = state["model"]
        model.model.load_state_dict(state)
    return model.to(config.device).eval(), ckpt


def support_points(support_mask: np.ndarray, grid_size: int) -> np.ndarray:
    """(S, 2) pixels of a grid_size x grid_size grid (CoTracker's margins) that fall on an instance (id > 0)."""
    m = np.asarray(support_mask)
    if grid_size <= 0 or m.ndim != 2:
        return np.zeros((0, 2))
    H, W = m.shape
    mx, my = W / 64.0, H / 64.0
    xs = np.linspace(mx, W - 1 - mx, grid_size) if grid_size > 1 else np.array([(W - 1) / 2.0])
    ys = np.linspace(my, H - 1 - my, grid_size) if grid_size > 1 else np.array([(H - 1) / 2.0])
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    on = m[np.clip(np.rint(pts[:, 1]).astype(int), 0, H - 1), np.clip(np.rint(pts[:, 0]).astype(int), 0, W - 1)] > 0
    return pts[on]


class CoTracker3:
    """Tracker backend over CoTracker3 (licence CC BY-NC 4.0: non-commercial use only).

    Args:
        config: Where the checkout and checkpoint are, the variant, device and support grid.
        model: An already built predictor with the hub model's call signature (used as is; nothing is
            loaded). Offline: `model(video (B,T,3,H,W) float 0..255, queries=(B,N,3) [t,x,y]) ->
            (tracks (B,T,N,2) pixels, visibility (B,T,N) bool)`; online: CoTracker's
            `model(video_chunk=..., is_first_step=True, queries=...)`, then chunks of 2 * model.step.

    Raises:
        CoTrackerUnavailable: no model given and none found where `config` points.
    """

    note = LICENCE_NOTE
    licence = LICENCE

    def __init__(self, config: CoTrackerConfig = CoTrackerConfig(), *, model: Any = None):
        self.config = config
        self.checkpoint: Path | None = None
        random = False
        if model is None:
            model, self.checkpoint = load_cotracker(config)
            random = self.checkpoint is None
        self.model = model
        self.name = f"cotracker3:{config.variant}" + (":random-weights" if random else "")
        _log_licence(config, random)

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "CoTracker3":
        """`--tracker cotracker3[:REPO_DIR]`: the checkout from the choice, else from the environment."""
        return cls(CoTrackerConfig.from_env(repo_dir=arg or None, device=device))

    def track(self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext | None = None, *,
              support_mask: np.ndarray | None = None) -> Track2D:
        """Track `query_uv` (K, 2) pixels given at frame 0 through `rollout.frames` (T, H, W, 3) uint8.

        With `support_mask` ((H, W) instance ids of frame 0), the support grid's points on the
        instances are tracked too and left out of the result.
        """
        import torch

        ctx = ctx or StageContext()
        frames = np.asarray(rollout.frames)
        if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"CoTracker3.track: rollout.frames should be (T, H, W, 3) uint8, got "
                             f"{frames.shape} {frames.dtype}.")
        q = np.asarray(query_uv, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 2:
            raise ValueError(f"CoTracker3.track: query_uv should have shape (K, 2), got {q.shape}.")
        T, H, W = frames.shape[:3]
        if support_mask is not None and np.shape(support_mask) != (H, W):
            raise ValueError(f"CoTracker3.track: support_mask should have shape ({H}, {W}), got {np.shape(support_mask)}.")
        K = q.shape[0]
        support = support_points(support_mask, self.config.grid_size) if support_mask is not None else np.zeros((0, 2))
        pts = np.concatenate([q, support], axis=0)
        N = pts.shape[0]
        if K == 0:
            return Track2D(rollout=rollout.index, uv=np.zeros((T, 0, 2)), visible=np.zeros((T, 0), bool),
                           fb_error=np.zeros((T, 0)), backend=self.name)
        ctx.check()
        ctx.progress(0.05, f"CoTracker3: {K} keypoints + {N - K} support points, {T} frames")
        dev = self.config.device
        video = torch.from_numpy(np.ascontiguousarray(frames)).to(dev).permute(0, 3, 1, 2)[None].float()
        queries = torch.zeros((1, N, 3), dtype=torch.float32, device=dev)
        queries[0, :, 1:] = torch.from_numpy(pts.astype(np.float32)).to(dev)
        with torch.inference_mode():
            if self.config.variant == "online":
                tracks, vis = self._online(video, queries, ctx)
            else:
                tracks, vis = self.model(video, queries=queries)
        tracks_np = _as_numpy(tracks)
        vis_np = _as_numpy(vis)
        if tracks_np.shape != (1, T, N, 2):
            raise ValueError(f"CoTracker3.track: the model returned tracks of shape {tracks_np.shape}, expected "
                             f"(1, {T}, {N}, 2) (B, T, N, 2).")
        if vis_np.shape == (1, T, N, 1):  # the README's layout
            vis_np = vis_np[..., 0]
        if vis_np.shape != (1, T, N):
            raise ValueError(f"CoTracker3.track: the model returned visibility of shape {vis_np.shape}, expected "
                             f"(1, {T}, {N}) (B, T, N).")
        uv = tracks_np[0, :, :K].astype(np.float64)
        if vis_np.dtype == bool:
            visible = vis_np[0, :, :K].copy()
        else:
            visible = vis_np[0, :, :K].astype(np.float64) > self.config.visibility_threshold
        uv[0] = q  # the queries are where they were asked for (CoTracker's predictor does the same)
        visible[0] = True
        inside = (np.isfinite(uv).all(axis=2) & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1)
                  & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1))
        visible &= inside
        fb_error = np.full((T, K), np.nan)
        fb_error[0] = 0.0
        ctx.progress(1.0, f"CoTracker3: tracked rollout {rollout.index}")
        return Track2D(rollout=rollout.index, uv=uv, visible=visible, fb_error=fb_error, backend=self.name)

    def _online(self, video, queries, ctx: StageContext):
        """CoTracker's online loop: first step registers the queries, then windows of 2 * step frames."""
        import torch

        step = int(self.model.step)
        T = video.shape[1]
        Tp = max(2 * step, int(math.ceil(T / step)) * step)
        if Tp > T:  # repeat the last frame so the last window is full; cropped afterwards
            video = torch.cat([video, video[:, -1:].expand(-1, Tp - T, -1, -1, -1)], dim=1)
        self.model(video_chunk=video, is_first_step=True, queries=queries)
        tracks = vis = None
        starts = list(range(0, Tp - step, step))
        for j, i in enumerate(starts):
            ctx.check()
            tracks, vis = self.model(video_chunk=video[:, i : i + 2 * step])
            ctx.progress(0.05 + 0.9 * (j + 1) / len(starts), f"CoTracker3 online: window {j + 1}/{len(starts)}")
        return tracks[:, :T], vis[:, :T]


def _as_numpy(x: Any) -> np.ndarray:
    import torch

    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        return (x.float() if x.is_floating_point() else x).numpy()
    return np.asarray(x)


def _log_licence(config: CoTrackerConfig, random_weights: bool) -> None:
    global _licence_logged
    if _licence_logged:
        return
    _licence_logged = True
    msg = (f"Tracking with CoTracker3 ({config.variant}{', random weights' if random_weights else ''}): "
           f"{LICENCE_NOTE}; results made with it inherit these terms.")
    if config.license_ack:
        log.info(msg)
    else:
        log.warning(msg)
