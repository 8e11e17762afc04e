"""The learned latent world model's networks and its weights file (the embedded plausibility backend).

- `WorldModelSpec`: the architecture's sizes (stored in the weights file's header).
- `Encoder`: a small conv net, frame (3, H, W) at the work size -> per-patch latents (D, H/4, W/4).
  The target encoder is a second `Encoder` kept as the EMA of the first (`ema_update`).
- `Predictor`: the C context latents of every patch -> the latents of the next M frames, predicted as a
  residual from the last context latent (a conv net over the patch grid and a half-resolution context path).
- `Decoder`: a linear per-patch pixel decoder, used only in training (it keeps small objects in the latents).
- `save_weights` / `read_weights`: a deterministic file (magic, JSON header, raw float32 little-endian),
  so the same training gives the same bytes and the same sha256.

`docs/world-model.md` describes the objective and the training split.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

MAGIC = b"EMBOALIGN-LATENT-WORLD-MODEL\n"
FORMAT_VERSION = 1
STRIDE = 4  # pixels of the work image per latent patch (two stride-2 convolutions)


@dataclass(frozen=True)
class WorldModelSpec:
    """Sizes of the latent world model (what a weights file must match)."""

    work_size: tuple[int, int] = (160, 120)  # (W, H) every frame is resized to (half of the tabletop's 320x240)
    width: int = 24  # encoder channels
    dim: int = 16  # D, latent channels per patch
    context: int = 8  # C context frames
    predict: int = 4  # M predicted frames
    hidden: int = 32  # predictor channels
    warp: int = 0  # 1: the predictor also forecasts a per-patch displacement and warps the last latent by it

    @staticmethod
    def from_dict(d: dict) -> "WorldModelSpec":
        """Inverse of `dataclasses.asdict` (tuples restored)."""
        d = dict(d)
        d["work_size"] = tuple(int(v) for v in d["work_size"])
        d.setdefault("warp", 0)  # files written before the option existed
        return WorldModelSpec(**{k: int(v) if k != "work_size" else v for k, v in d.items()})


class Encoder(nn.Module):
    """(B, 3, H, W) frames in [0, 1] -> (B, D, H/4, W/4) per-patch latents (4 x 4 patches, then two 1 x 1 layers)."""

    def __init__(self, spec: WorldModelSpec):
        super().__init__()
        w, d = spec.width, spec.dim
        self.c1 = nn.Conv2d(3, w, STRIDE, stride=STRIDE)
        self.c2 = nn.Conv2d(w, w, 1)
        self.c3 = nn.Conv2d(w, d, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Latents of a batch of frames."""
        x = F.gelu(self.c1(x - 0.5))
        x = F.gelu(self.c2(x))
        return self.c3(x)


class Predictor(nn.Module):
    """(B, C, D, h, w) context latents -> (B, M, D, h, w) predicted latents (a residual from the last one).

    A per-patch path at the latent grid plus a context path at half its resolution (three 3 x 3
    convolutions, receptive field about +-6 patches), added back before the output layer. With
    `spec.warp` the output also holds a displacement per patch and predicted frame: the last latent is
    warped by it (bilinear) before the residual is added, so moving things are moved, not redrawn.
    """

    def __init__(self, spec: WorldModelSpec):
        super().__init__()
        c, m, d, h = spec.context, spec.predict, spec.dim, spec.hidden
        self.m, self.d = m, d
        self.inp = nn.Conv2d(c * d, h, 1)
        self.down = nn.Conv2d(h, h, 3, stride=2, padding=1)
        self.b1 = nn.Conv2d(h, h, 3, padding=1)
        self.b2 = nn.Conv2d(h, h, 3, padding=1)
        self.mix = nn.Conv2d(h, h, 1)
        self.out = nn.Conv2d(h, m * d, 1)
        self.warp = bool(spec.warp)
        if self.warp:  # per predicted frame a displacement (patches), starting at zero: the identity warp
            self.flow = nn.Conv2d(h, m * 2, 1)
            nn.init.zeros_(self.flow.weight)
            nn.init.zeros_(self.flow.bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Predicted latents of the next M frames."""
        B, C, D, H, W = z.shape
        last = z[:, -1:]
        x = F.gelu(self.inp((z - last).reshape(B, C * D, H, W)))
        y = F.gelu(self.down(x))
        y = y + F.gelu(self.b1(y))
        y = y + F.gelu(self.b2(y))
        x = x + F.interpolate(y, size=(H, W), mode="nearest")
        x = F.gelu(self.mix(x))
        delta = self.out(x).reshape(B, self.m, self.d, H, W)
        if not self.warp:
            return last + delta
        flow = self.flow(x).reshape(B * self.m, 2, H, W)  # (dx, dy) in patches: where each patch's content comes from
        ys, xs = torch.meshgrid(torch.arange(H, dtype=z.dtype), torch.arange(W, dtype=z.dtype), indexing="ij")
        gx = (xs[None] + flow[:, 0]) * (2.0 / max(W - 1, 1)) - 1.0
        gy = (ys[None] + flow[:, 1]) * (2.0 / max(H - 1, 1)) - 1.0
        src = last.expand(B, self.m, D, H, W).reshape(B * self.m, D, H, W)
        warped = F.grid_sample(src, torch.stack([gx, gy], -1), mode="bilinear", padding_mode="border", align_corners=True)
        return warped.reshape(B, self.m, D, H, W) + delta


class Decoder(nn.Module):
    """(B, D, h, w) latents -> (B, 3, 4h, 4w) pixels: training only (keeps what is small in the frame)."""

    def __init__(self, spec: WorldModelSpec):
        super().__init__()
        self.lin = nn.Conv2d(spec.dim, 3 * STRIDE * STRIDE, 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Reconstructed frames in [0, 1] - 0.5."""
        return F.pixel_shuffle(self.lin(z), STRIDE)


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, momentum: float) -> None:
    """target <- momentum * target + (1 - momentum) * online, parameter by parameter."""
    for pt, po in zip(target.parameters(), online.parameters()):
        pt.mul_(momentum).add_(po.detach(), alpha=1.0 - momentum)


def sha256_file(path: Path | str) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_weights(path: Path | str, spec: WorldModelSpec, tensors: dict[str, torch.Tensor], meta: dict) -> str:
    """Write the weights file (deterministic bytes) and return its sha256.

    Args:
        path: the file to write (its folder is created).
        spec: the architecture.
        tensors: name -> tensor ("encoder.*", "target.*", "predictor.*").
        meta: JSON-able training record (seeds, steps, losses).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = sorted(tensors)
    entries, blobs, offset = [], [], 0
    for name in names:
        a = tensors[name].detach().cpu().to(torch.float32).contiguous().numpy().astype("<f4")
        entries.append({"name": name, "shape": list(a.shape), "offset": offset})
        blobs.append(a.tobytes())
        offset += a.nbytes
    header = json.dumps({"format": FORMAT_VERSION, "spec": asdict(spec), "tensors": entries, "meta": meta},
                        sort_keys=True).encode()
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(MAGIC + struct.pack("<Q", len(header)) + header)
        for b in blobs:
            f.write(b)
    tmp.replace(path)
    return sha256_file(path)


def read_weights(path: Path | str) -> tuple[WorldModelSpec, dict[str, torch.Tensor], dict]:
    """(spec, tensors, meta) of a weights file; ValueError naming the file if it is not one."""
    path = Path(path)
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise ValueError(f"{path}: not a latent world model weights file (bad magic).")
    try:
        (n,) = struct.unpack("<Q", data[len(MAGIC) : len(MAGIC) + 8])
        start = len(MAGIC) + 8
        header = json.loads(data[start : start + n])
        if header.get("format") != FORMAT_VERSION:
            raise ValueError(f"format {header.get('format')!r}, expected {FORMAT_VERSION}")
        spec = WorldModelSpec.from_dict(header["spec"])
        body = memoryview(data)[start + n :]
        tensors = {}
        for e in header["tensors"]:
            count = int(np.prod(e["shape"])) if e["shape"] else 1
            a = np.frombuffer(body, dtype="<f4", count=count, offset=int(e["offset"])).reshape(e["shape"])
            tensors[e["name"]] = torch.from_numpy(a.astype(np.float32))
    except (ValueError, KeyError, TypeError, struct.error) as exc:
        raise ValueError(f"{path}: corrupt latent world model weights file ({exc}).") from exc
    return spec, tensors, header.get("meta", {})


def module_tensors(encoder: Encoder, target: Encoder, predictor: Predictor) -> dict[str, torch.Tensor]:
    """The tensors a weights file holds, by name."""
    out = {}
    for prefix, mod in (("encoder", encoder), ("target", target), ("predictor", predictor)):
        for k, v in mod.state_dict().items():
            out[f"{prefix}.{k}"] = v
    return out


def build_modules(spec: WorldModelSpec, tensors: dict[str, torch.Tensor]) -> tuple[Encoder, Encoder, Predictor]:
    """(encoder, target encoder, predictor) in eval mode with the given tensors; ValueError on any mismatch."""
    mods = (Encoder(spec), Encoder(spec), Predictor(spec))
    for prefix, mod in zip(("encoder", "target", "predictor"), mods):
        sub = {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
        expected = mod.state_dict()
        if set(sub) != set(expected):
            raise ValueError(f"{prefix}: tensors {sorted(set(sub) ^ set(expected))} missing or unexpected")
        for k, v in expected.items():
            if tuple(sub[k].shape) != tuple(v.shape):
                raise ValueError(f"{prefix}.{k}: shape {tuple(sub[k].shape)}, expected {tuple(v.shape)}")
        mod.load_state_dict(sub)
        mod.eval()
        for p in mod.parameters():
            p.requires_grad_(False)
    return mods
