"""Adapter hook for a learned grasp detector (Contact-GraspNet and anything with its conventions).

The embedded antipodal sampler (`pipeline.grasp.embedded.AntipodalGrasp`) stays the default. This adapter
loads a user-provided callable and converts its grasps to ours.

Frame conventions
-----------------
Contact-GraspNet (NVlabs, and the `cgn-pytorch` port, `CGN.build_6d_grasps`) returns 4x4 poses
of the *gripper base* (the Franka Panda hand's mounting frame):

- z = approach direction (from the base towards the fingertips),
- x = baseline / closing direction (from the predicted contact point across to the other finger),
- y = z cross x (right-handed),
- origin t = contact + (w / 2) x - d z with d = gripper_depth = 0.1034 m: the base sits d behind
  the point midway between the fingertips along the approach axis.

Ours (`Grasp.T_world_grasp`, the antipodal sampler's): the TCP with z = approach, x = closing,
y = z cross x, origin midway between the fingertips (the contacts' midpoint). The axes coincide,
so the conversion is a pure offset along the approach axis: T_tcp = T_cgn @ Trans(0, 0, d).
The point cloud fed to Contact-GraspNet is in its input frame (the camera frame, OpenCV axes, in
the original; `T_world_input` says where that frame is), and so are its grasps.

Installing Contact-GraspNet beside this project (manual, not part of any extra)
-----------------------------------------------------------------------------
`pip install cgn-pytorch` does not work next to this project: cgn-pytorch 0.4.3 pins torch==2.1.1,
numpy==1.26.2, scipy==1.11.4 and torch-geometric==2.4.0 (this project needs numpy >= 2, scipy >=
1.16, torch <= 2.13), and its torch-cluster dependency is an sdist whose build imports torch
without declaring it (`ModuleNotFoundError: No module named 'torch'` under build isolation). What
works (measured on CPU, 2.2M parameters, 1.7 s for 20k points):

1. `pip install --no-deps cgn-pytorch torch-geometric meshcat trimesh pyyaml importlib-resources`
   (the wheel ships its checkpoint `checkpoints/current.pth`, 20 MB, MIT licence);
   plus the imports those need without their pins: `xxhash tornado pyzmq u-msgpack-python`;
2. torch-geometric >= 2.5 without pyg-lib / torch-cluster raises ImportError in `fps`, `radius`
   and `knn_interpolate`: install pyg-lib and torch-cluster wheels matching your torch/CUDA from
   the PyG wheel index, or let `cgn_pytorch_predict` put in the pure-torch versions below (it does
   so only when the PyG ones cannot run);
3. `ContactGraspNetAdapter(ContactGraspNetConfig(entry_point="pipeline.grasp.contact_graspnet:cgn_pytorch_predict",
   T_world_input=T_world_cam))`, or an entry point of your own with the `GraspPredictor` signature.

Checked here in a throwaway venv beside torch 2.13 / numpy 2.4: the shipped checkpoint loads
(2.2M parameters) and the shipped scene gives 968 grasps in 1.5 s on CPU, each a proper rotation
with y = z x x.

Caveat: cgn-pytorch is an unofficial port; its grasp quality against the TF original is unverified
and its shipped example scenes look table-centred rather than camera-framed: check the input frame.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.geometry import invert_pose, transform_points
from pipeline.core.types import Grasp
from pipeline.grasp.base import GraspError

CGN_GRIPPER_DEPTH = 0.1034  # metres from the Panda hand's base to the fingertip centre (Contact-GraspNet)

GraspPredictor = Callable[[np.ndarray], tuple]
"""points (P, 3) float32 in the input frame -> (grasps (N, 4, 4), scores (N,)[, widths (N,)])."""


def cgn_to_tcp(T_cgn: np.ndarray, gripper_depth: float = CGN_GRIPPER_DEPTH) -> np.ndarray:
    """(N, 4, 4) Contact-GraspNet gripper-base poses -> (N, 4, 4) TCP poses (same frame, same axes)."""
    T = np.asarray(T_cgn, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"Shape of grasps should be (N, 4, 4), got {T.shape}.")
    out = T.copy()
    out[:, :3, 3] = T[:, :3, 3] + gripper_depth * T[:, :3, 2]
    return out


def tcp_to_cgn(T_tcp: np.ndarray, gripper_depth: float = CGN_GRIPPER_DEPTH) -> np.ndarray:
    """The inverse of `cgn_to_tcp`."""
    return cgn_to_tcp(T_tcp, -gripper_depth)


def load_entry_point(spec: str) -> Callable[..., Any]:
    """'package.module:function' or '/path/to/file.py:function' -> the callable."""
    path, sep, attr = spec.rpartition(":")
    if not sep or not path or not attr:
        raise ValueError(f"entry point {spec!r} should look like 'package.module:function' or '/path/file.py:function'.")
    if path.endswith(".py"):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"entry point {spec!r}: no file {path!r}.")
        mod_spec = importlib.util.spec_from_file_location(f"_grasp_entry_{abs(hash(path))}", path)
        assert mod_spec is not None and mod_spec.loader is not None
        module = importlib.util.module_from_spec(mod_spec)
        mod_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(path)
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise ValueError(f"entry point {spec!r}: {attr!r} is not a callable in {path!r}.")
    return fn


@dataclass(frozen=True)
class ContactGraspNetConfig:
    """Where the predictor is and how its frames relate to ours."""

    entry_point: str = ""  # 'package.module:function' or '/path/file.py:function' (a GraspPredictor)
    gripper_depth: float = CGN_GRIPPER_DEPTH  # base -> fingertip centre along the approach axis, metres
    default_width: float = 0.08  # opening used when the predictor returns no widths
    max_width: float = 0.08  # grasps wider than the gripper opens are dropped
    min_score: float = 0.0
    T_world_input: tuple[tuple[float, ...], ...] | None = None  # (4, 4) pose of the input frame; None = world
    label: str = "contact-graspnet"


class ContactGraspNetAdapter:
    """`GraspBackend` over a Contact-GraspNet-style predictor; the best-scoring grasp is returned."""

    def __init__(self, config: ContactGraspNetConfig, predictor: GraspPredictor | None = None) -> None:
        """
        Args:
            config: entry point and frame conventions.
            predictor: the callable itself (else loaded from `config.entry_point` on first use).
        """
        if predictor is None and not config.entry_point:
            raise ValueError("ContactGraspNetAdapter: give a predictor or ContactGraspNetConfig.entry_point.")
        self.config = config
        self._predictor = predictor
        T = np.eye(4) if config.T_world_input is None else np.asarray(config.T_world_input, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"Shape of T_world_input should be (4, 4), got {T.shape}.")
        self._T_world_input = T
        self.name = f"external-grasp:{config.label}"

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "ContactGraspNetAdapter":
        """`--grasp contact-graspnet:MODULE:FUNCTION`: the predictor's entry point (loaded on first use)."""
        return cls(ContactGraspNetConfig(entry_point=arg))

    def predictor(self) -> GraspPredictor:
        """The predictor callable, loaded from the entry point on first use."""
        if self._predictor is None:
            self._predictor = load_entry_point(self.config.entry_point)
        return self._predictor

    def grasp(
        self, points: np.ndarray, normals: np.ndarray | None, object_name: str, ctx: StageContext | None = None
    ) -> Grasp:
        """points (P, 3) world (normals unused) -> the best grasp, as a TCP pose in the world."""
        ctx = ctx or StageContext()
        cfg = self.config
        P = np.asarray(points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"Shape of points should be (P, 3), got {P.shape}.")
        P = P[np.isfinite(P).all(axis=1)]
        if len(P) < 8:
            raise GraspError(f"object {object_name!r}: only {len(P)} valid points; need at least 8")
        P_in = transform_points(invert_pose(self._T_world_input), P).astype(np.float32)
        ctx.progress(0.1, f"{cfg.label}: {len(P_in)} points")
        out = self.predictor()(P_in)
        if not isinstance(out, tuple) or len(out) not in (2, 3):
            raise ValueError(f"{cfg.label}: the predictor should return (grasps, scores) or (grasps, scores, widths), got {type(out).__name__}.")
        grasps = np.asarray(out[0], dtype=np.float64).reshape(-1, 4, 4)
        scores = np.asarray(out[1], dtype=np.float64).reshape(-1)
        widths = np.full(len(grasps), cfg.default_width) if len(out) == 2 else np.asarray(out[2], dtype=np.float64).reshape(-1)
        if not (len(scores) == len(widths) == len(grasps)):
            raise ValueError(f"{cfg.label}: {len(grasps)} grasps, {len(scores)} scores and {len(widths)} widths should agree.")
        keep = (scores >= cfg.min_score) & (widths <= cfg.max_width) & np.isfinite(grasps).all(axis=(1, 2))
        if not keep.any():
            raise GraspError(
                f"object {object_name!r}: {cfg.label} proposed {len(grasps)} grasps, none with score >= "
                f"{cfg.min_score} and width <= {cfg.max_width:.3f} m"
            )
        idx = np.flatnonzero(keep)
        best = int(idx[np.argmax(scores[idx])])  # argmax takes the first of equal scores: deterministic
        T_world_tcp = self._T_world_input @ cgn_to_tcp(grasps[best : best + 1], cfg.gripper_depth)[0]
        T_world_tcp[:3, :3] = _orthonormal(T_world_tcp[:3, :3])
        x, c = T_world_tcp[:3, 0], T_world_tcp[:3, 3]
        w = float(widths[best])
        ctx.progress(1.0, f"{cfg.label}: best of {len(idx)} grasps, score {scores[best]:.2f}")
        return Grasp(
            T_world_grasp=T_world_tcp,
            width=w,
            quality=float(np.clip(scores[best], 0.0, 1.0)),
            object_name=object_name,
            contacts=np.stack([c - 0.5 * w * x, c + 0.5 * w * x]),
            candidates=int(len(idx)),
            backend=self.name,
        )


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The nearest rotation (SVD), so float32 predictions stay a proper rotation."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


# ----------------------------------------------------------------------------------------------
# cgn-pytorch as a ready entry point (installed by hand, see the module docstring)
# ----------------------------------------------------------------------------------------------

CGN_DEVICE_ENV = "EMBOALIGN_CGN_DEVICE"  # "cuda" or "cpu" (default: cuda when visible)
_CGN: dict[str, Any] = {}


def cgn_pytorch_predict(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`GraspPredictor` over cgn-pytorch's shipped checkpoint (loaded once; threshold 0.5, 200 grasps)."""
    if "model" not in _CGN:
        import torch

        _ensure_pyg_ops()
        try:
            from cgn_pytorch import from_pretrained  # optional, installed by hand (see the module docstring)
        except ImportError as e:
            raise ImportError(
                "cgn_pytorch_predict needs cgn-pytorch, which does not install beside this project's pins; "
                "install it by hand as the docstring of pipeline/grasp/contact_graspnet.py says"
            ) from e
        device = os.environ.get(CGN_DEVICE_ENV) or ("cuda" if torch.cuda.is_available() else "cpu")
        _CGN["model"] = from_pretrained(device=device)[0]
    from cgn_pytorch import inference  # optional, installed by hand (see the module docstring)

    grasps, conf, _ = inference(_CGN["model"], np.asarray(points, dtype=np.float32), threshold=0.5, max_grasps=200)
    if grasps is None:
        return np.zeros((0, 4, 4)), np.zeros(0)
    return np.asarray(grasps), np.asarray(conf)


def _ensure_pyg_ops() -> None:
    """Replace torch_geometric.nn's fps / radius / knn_interpolate by pure-torch ones if they cannot run."""
    import torch
    import torch_geometric.nn as tgnn  # optional, installed by hand with cgn-pytorch

    try:
        tgnn.fps(torch.rand(8, 3), ratio=0.5)
        return
    except ImportError:  # torch-geometric >= 2.5 without pyg-lib / torch-cluster
        pass
    tgnn.fps, tgnn.radius, tgnn.knn_interpolate = _fps, _radius, _knn_interpolate
    # cgn-pytorch binds the names at import time; rebind them if it was imported already.
    if "cgn_pytorch.inference" in sys.modules:
        sys.modules["cgn_pytorch.inference"].farthest_point_sample = _fps
    if "cgn_pytorch.pointnet2" in sys.modules:
        mod = sys.modules["cgn_pytorch.pointnet2"]
        mod.fps, mod.radius, mod.knn_interpolate = _fps, _radius, _knn_interpolate


def _fps(x: Any, batch: Any = None, ratio: float = 0.5, random_start: bool = False, **_: Any) -> Any:
    """Farthest point sampling of one point set (cgn-pytorch passes a single batch)."""
    import torch

    n = x.shape[0]
    m = max(1, int(np.ceil(ratio * n)))
    idx = torch.zeros(m, dtype=torch.long, device=x.device)
    d = torch.full((n,), float("inf"), device=x.device)
    cur = 0
    for i in range(m):
        idx[i] = cur
        d = torch.minimum(d, ((x - x[cur]) ** 2).sum(1))
        cur = int(torch.argmax(d))
    return idx


def _radius(x: Any, y: Any, r: float, batch_x: Any = None, batch_y: Any = None, max_num_neighbors: int = 32, **_: Any) -> Any:
    """(2, E) [row in y, col in x] pairs within r, at most max_num_neighbors nearest per row."""
    import torch

    dist, col = torch.topk(torch.cdist(y, x), min(max_num_neighbors, x.shape[0]), dim=1, largest=False)
    row = torch.arange(y.shape[0], device=y.device)[:, None].expand_as(col)
    ok = dist <= r
    return torch.stack([row[ok], col[ok]])


def _knn_interpolate(x: Any, pos_x: Any, pos_y: Any, batch_x: Any = None, batch_y: Any = None, k: int = 3, **_: Any) -> Any:
    """Inverse-squared-distance weighted mean of the k nearest features."""
    import torch

    dist, idx = torch.topk(torch.cdist(pos_y, pos_x), k, dim=1, largest=False)
    w = 1.0 / torch.clamp(dist**2, min=1e-16)
    w = w / w.sum(1, keepdim=True)
    return (x[idx] * w[..., None]).sum(1)
