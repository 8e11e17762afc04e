"""Import a real RGB-D scene from files into an `Observation` (pure functions, no UI).

Inputs (docs/import.md):

- RGB: a PNG or JPEG (8-bit; 16-bit PNGs are reduced to 8 bits, an alpha channel is dropped).
- Depth in one of `DEPTH_FORMATS`: ``png-mm`` (16-bit PNG, millimetres), ``npy-m`` (a 2-D float .npy,
  metres) or ``raw-u16-mm`` (headerless little-endian uint16, millimetres, needs the image size).
  0, negative and non-finite values are invalid (stored as 0).
- Intrinsics: a 3x3 matrix as text (9 numbers; commas, brackets and ``#`` comments allowed) or JSON:
  a 3x3 list, ``{"K": [[...]]}`` or ``{"fx", "fy", "cx", "cy"}`` (optional ``"skew"``, and optional
  ``"width"`` / ``"height"`` that must match the image).
- Extrinsics (optional): the 4x4 camera-to-robot-base transform T_world_cam (3x4 accepted) as text or
  JSON (a list, or under ``"T_world_cam"``, ``"T_base_cam"``, ``"T"``, ``"matrix"`` or ``"extrinsics"``),
  translation in metres. Without it the scene is *camera-framed*: T_world_cam = identity.
- Instance masks: PNG label images (integer ids, 0 = background; names from an optional sidecar
  ``<stem>.json`` ``{"<id>": "name"}``, else ``<stem>_<id>``) or one binary PNG per object (name = the
  file stem). Several files are merged in the order given; ids are renumbered 1..n; where masks
  overlap the later file wins.

Every problem raises `SceneImportError(file, field, message)`, printed as ``FILE: FIELD: message``
with what was expected and, where it can tell, the fix.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Camera, Observation
from pipeline.depth.lifting import backproject

DEPTH_FORMATS: tuple[str, ...] = ("png-mm", "npy-m", "raw-u16-mm")
BACKEND = "import:files"

# Depth medians outside this range (metres) are not a tabletop / room-scale RGB-D scene.
DEPTH_MIN_M = 0.05
DEPTH_MAX_M = 20.0


class SceneImportError(ValueError):
    """An input file of a scene import is unreadable or implausible."""

    def __init__(self, file: str | Path, field: str, message: str) -> None:
        self.file, self.field, self.message = str(file), field, message
        super().__init__(f"{self.file}: {field}: {message}")


@dataclass(frozen=True)
class SceneFiles:
    """What an import read, beside the observation (for the session and the summary)."""

    observation: Observation
    camera_framed: bool  # no extrinsics: T_world_cam is the identity
    mask_files: tuple[str, ...]
    depth_format: str


# ----------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------


def read_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a PNG or JPEG."""
    path = Path(path)
    if not path.is_file():
        raise SceneImportError(path, "rgb", "no such file (expected a PNG or JPEG image)")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SceneImportError(path, "rgb", "OpenCV could not read it as an image (expected PNG or JPEG)")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise SceneImportError(path, "rgb", f"expected 8- or 16-bit pixels, got {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise SceneImportError(path, "rgb", f"expected 1, 3 or 4 channels, got {img.shape[2]}")
    return np.ascontiguousarray(img)


def parse_size(text: str | Sequence[int] | None) -> tuple[int, int] | None:
    """``"640x480"`` (or a (W, H) pair) -> (W, H); None stays None."""
    if text is None:
        return None
    if not isinstance(text, str):
        w, h = (int(x) for x in text)
        return w, h
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise SceneImportError("--size", "size", f"expected WIDTHxHEIGHT in pixels such as 640x480, got {text!r}")
    return int(m.group(1)), int(m.group(2))


# ----------------------------------------------------------------------------------------------
# Depth
# ----------------------------------------------------------------------------------------------


def read_depth(path: str | Path, depth_format: str = "png-mm", size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) float32 depth in metres, 0 where invalid, checked for the stated unit.

    Args:
        path: the depth file.
        depth_format: one of `DEPTH_FORMATS`.
        size: (W, H); required for ``raw-u16-mm``.
    """
    path = Path(path)
    if depth_format not in DEPTH_FORMATS:
        raise SceneImportError(path, "depth-format",
                               f"expected one of {', '.join(DEPTH_FORMATS)}, got {depth_format!r}")
    if not path.is_file():
        raise SceneImportError(path, "depth", "no such file")
    if depth_format == "png-mm":
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            hint = "; for a .npy in metres use --depth-format npy-m" if path.suffix.lower() == ".npy" else ""
            raise SceneImportError(path, "depth", f"OpenCV could not read it as a PNG{hint}")
        if raw.ndim == 3:
            if raw.shape[2] >= 3 and not (np.array_equal(raw[..., 0], raw[..., 1])
                                          and np.array_equal(raw[..., 0], raw[..., 2])):
                raise SceneImportError(path, "depth", "a colour image (a colourised depth picture?); expected a "
                                       "single-channel 16-bit PNG of millimetres")
            raw = raw[..., 0]
        if raw.dtype != np.uint16:
            raise SceneImportError(path, "depth", f"{raw.dtype} pixels cannot hold millimetres; expected a 16-bit "
                                   "PNG (cv2.imwrite of a uint16 array)")
        values = raw.astype(np.float64)
        metres = values / 1000.0
    elif depth_format == "raw-u16-mm":
        if size is None:
            raise SceneImportError(path, "size", "raw-u16-mm has no header: pass --size WIDTHxHEIGHT")
        w, h = size
        n = path.stat().st_size
        if n != 2 * w * h:
            raise SceneImportError(path, "size", f"{n} bytes, but {w}x{h} uint16 pixels need {2 * w * h}; "
                                   "check --size (width first)")
        values = np.fromfile(path, dtype="<u2").reshape(h, w).astype(np.float64)
        metres = values / 1000.0
    else:
        try:
            values = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            hint = "; for a 16-bit PNG use --depth-format png-mm" if path.suffix.lower() == ".png" else ""
            raise SceneImportError(path, "depth", f"not a readable .npy ({e}){hint}") from None
        values = np.squeeze(np.asarray(values))
        numeric = np.issubdtype(values.dtype, np.floating) or np.issubdtype(values.dtype, np.integer)
        if values.ndim != 2 or not numeric:
            raise SceneImportError(path, "depth", f"expected a 2-D numeric array (H, W), got {values.dtype} "
                                   f"{values.shape}")
        values = values.astype(np.float64)
        metres = values
    metres = np.where(np.isfinite(metres) & (metres > 0), metres, 0.0)
    check_depth_units(metres, values, depth_format, path)
    return metres.astype(np.float32)


def check_depth_units(metres: np.ndarray, values: np.ndarray, depth_format: str, path: str | Path) -> None:
    """Raise if the median valid depth is implausible for the stated unit, suggesting the right one."""
    valid = metres > 0
    if not valid.any():
        raise SceneImportError(path, "depth", "no valid pixel (every value is 0, negative or not finite)")
    med_m = float(np.median(metres[valid]))
    med_raw = float(np.median(values[valid]))
    if DEPTH_MIN_M <= med_m <= DEPTH_MAX_M:
        return

    def plausible(m: float) -> bool:
        return DEPTH_MIN_M <= m <= DEPTH_MAX_M

    if depth_format in ("png-mm", "raw-u16-mm"):
        if med_m < DEPTH_MIN_M and plausible(med_raw):
            raise SceneImportError(path, "depth", f"median {med_raw:g} as millimetres is {med_m * 1000:.2f} mm: "
                                   "looks like metres: use --depth-format npy-m (save the metres as float .npy)")
        if med_m > DEPTH_MAX_M and plausible(med_m / 10.0):
            raise SceneImportError(path, "depth", f"median {med_raw:g} as millimetres is {med_m:.1f} m: looks like "
                                   "0.1 mm units: divide by 10 to get millimetres")
    else:
        if med_m > DEPTH_MAX_M and plausible(med_m / 1000.0):
            raise SceneImportError(path, "depth", f"median {med_m:g} as metres: looks like millimetres: use "
                                   "--depth-format png-mm (16-bit PNG) or divide the array by 1000")
        if med_m < DEPTH_MIN_M:
            raise SceneImportError(path, "depth", f"median {med_m:g} as metres is closer than {DEPTH_MIN_M} m: looks "
                                   "like normalised or relative depth; expected metric depth in metres")
    raise SceneImportError(path, "depth", f"median valid depth {med_m:g} m is outside {DEPTH_MIN_M}..{DEPTH_MAX_M} m; "
                           f"check the unit of --depth-format {depth_format}")


# ----------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------


def _numbers_from_text(text: str) -> list[float]:
    text = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    tokens = re.sub(r"[,;\[\]()]", " ", text).split()
    return [float(t) for t in tokens]


def _read_matrix(path: Path, field: str, sizes: dict[int, tuple[int, int]],
                 keys: tuple[str, ...]) -> tuple[np.ndarray, dict]:
    """A matrix from text or JSON; returns (matrix, the JSON object it came from or {})."""
    if not path.is_file():
        raise SceneImportError(path, field, "no such file")
    text = path.read_text(errors="replace")
    obj: dict = {}
    data = None
    stripped = text.lstrip()
    if stripped.startswith("{") or stripped.startswith("[["):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            if stripped.startswith("{"):
                raise SceneImportError(path, field, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    if isinstance(data, dict):
        obj = data
        key = next((k for k in keys if k in data), None)
        if key is None:
            return np.zeros((0,)), obj
        data = data[key]
    if data is not None:
        try:
            flat = np.asarray(data, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise SceneImportError(path, field, "expected a matrix of numbers") from None
    else:
        try:
            flat = np.asarray(_numbers_from_text(text), dtype=np.float64)
        except ValueError as e:
            raise SceneImportError(path, field, f"expected numbers only ({e})") from None
    shape = sizes.get(flat.size)
    if shape is None:
        want = " or ".join(f"{r}x{c}" for r, c in sizes.values())
        raise SceneImportError(path, field, f"expected a {want} matrix, got {flat.size} numbers")
    return flat.reshape(shape), obj


def read_intrinsics(path: str | Path, width: int, height: int) -> np.ndarray:
    """(3, 3) float64 K from text or JSON, checked against the image size."""
    path = Path(path)
    K, obj = _read_matrix(path, "K", {9: (3, 3)}, ("K", "camera_matrix", "intrinsics"))
    if K.size == 0:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in obj]
        if missing:
            raise SceneImportError(path, "K", f"expected {{\"K\": [[...]]}} or fx, fy, cx, cy; "
                                   f"missing {', '.join(missing)}")
        try:
            fx, fy, cx, cy = (float(obj[k]) for k in ("fx", "fy", "cx", "cy"))
            skew = float(obj.get("skew", 0.0))
        except (TypeError, ValueError):
            raise SceneImportError(path, "K", "fx, fy, cx, cy should be numbers") from None
        K = np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    for key, have in (("width", width), ("height", height)):
        if key in obj and obj[key] is not None and int(obj[key]) != have:
            raise SceneImportError(path, key, f"the intrinsics are for {obj.get('width')}x{obj.get('height')} but "
                                   f"the image is {width}x{height}; scale K to the image (fx, cx by the width "
                                   "ratio, fy, cy by the height ratio)")
    check_intrinsics(K, width, height, path)
    return K


def check_intrinsics(K: np.ndarray, width: int, height: int, path: str | Path = "intrinsics") -> None:
    """Raise unless K is a finite pinhole matrix with fx, fy > 0 and the principal point in the image."""
    if not np.all(np.isfinite(K)):
        raise SceneImportError(path, "K", "holds a non-finite value")
    if abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1.0) > 1e-9:
        raise SceneImportError(path, "K", f"expected an upper-triangular matrix with last row [0, 0, 1], got "
                               f"rows 2-3 {K[1].tolist()} {K[2].tolist()}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        raise SceneImportError(path, "K.fx/fy", f"focal lengths must be > 0 pixels, got fx={fx:g}, fy={fy:g}"
                               + (" (singular K)" if fx == 0 or fy == 0 else ""))
    if not (0 < cx < width and 0 < cy < height):
        raise SceneImportError(path, "K.cx/cy", f"principal point ({cx:g}, {cy:g}) should lie inside the "
                               f"{width}x{height} image (K for another resolution, or normalised?)")


def read_extrinsics(path: str | Path) -> np.ndarray:
    """(4, 4) float64 T_world_cam (camera to robot base) from text or JSON, checked to be rigid."""
    path = Path(path)
    keys = ("T_world_cam", "T_base_cam", "T", "matrix", "extrinsics")
    T, _ = _read_matrix(path, "T_world_cam", {16: (4, 4), 12: (3, 4)}, keys)
    if T.size == 0:
        raise SceneImportError(path, "T_world_cam", f"expected a 4x4 list or one of the keys {', '.join(keys)}")
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    check_extrinsics(T, path)
    return T


def check_extrinsics(T: np.ndarray, path: str | Path = "extrinsics") -> None:
    """Raise unless T is a finite rigid transform in metres."""
    if not np.all(np.isfinite(T)):
        raise SceneImportError(path, "T_world_cam", "holds a non-finite value")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise SceneImportError(path, "T_world_cam", f"last row should be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > 1e-3 or np.linalg.det(R) < 0:
        raise SceneImportError(path, "T_world_cam.R", f"the rotation block is not a rotation (|R^T R - I| = {err:.2g}, "
                               f"det {np.linalg.det(R):.3g}); expected a camera-to-base rigid transform")
    dist = float(np.linalg.norm(T[:3, 3]))
    if dist > 10.0:
        hint = ": looks like millimetres, divide the translation by 1000" if dist / 1000.0 <= 10.0 else ""
        raise SceneImportError(path, "T_world_cam.t", f"the camera is {dist:g} m from the robot base{hint}; "
                               "expected metres")


# ----------------------------------------------------------------------------------------------
# Masks
# ----------------------------------------------------------------------------------------------


def _read_mask_image(path: Path) -> np.ndarray:
    if not path.is_file():
        raise SceneImportError(path, "mask", "no such file")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SceneImportError(path, "mask", "OpenCV could not read it as an image (expected a PNG)")
    if img.ndim == 3:
        ch = img[..., :3]
        if not (np.array_equal(ch[..., 0], ch[..., 1]) and np.array_equal(ch[..., 0], ch[..., 2])):
            raise SceneImportError(path, "mask", "a colour image; expected a single-channel label image (integer "
                                   "ids) or a binary mask")
        img = ch[..., 0]
    if not np.issubdtype(img.dtype, np.integer):
        raise SceneImportError(path, "mask", f"expected integer pixels, got {img.dtype}")
    return img


def _sidecar_names(path: Path) -> dict[int, str]:
    side = path.with_suffix(".json")
    if not side.is_file():
        return {}
    try:
        data = json.loads(side.read_text())
        return {int(k): str(v) for k, v in data.items()}
    except (json.JSONDecodeError, AttributeError, TypeError, ValueError):
        raise SceneImportError(side, "names", 'expected a JSON object {"<id>": "object name", ...}') from None


def read_masks(paths: Sequence[str | Path], width: int, height: int) -> tuple[np.ndarray, dict[int, str]]:
    """Merge mask files into an (H, W) int32 instance image and {id: name}.

    A file with one non-zero value is a binary mask named by its stem; one with several is a label
    image whose ids are named from ``<stem>.json`` or ``<stem>_<id>``.
    """
    out = np.zeros((height, width), dtype=np.int32)
    names: dict[int, str] = {}
    next_id = 1
    for p in paths:
        p = Path(p)
        img = _read_mask_image(p)
        if img.shape != (height, width):
            raise SceneImportError(p, "size", f"mask is {img.shape[1]}x{img.shape[0]} but the RGB image is "
                                   f"{width}x{height}; masks must be registered to the RGB pixels")
        values = [int(v) for v in np.unique(img) if v != 0]
        if not values:
            raise SceneImportError(p, "mask", "no non-zero pixel: an empty mask")
        side = _sidecar_names(p)
        if len(values) == 1:
            out[img != 0] = next_id
            names[next_id] = side.get(values[0], p.stem)
            next_id += 1
            continue
        for v in values:
            out[img == v] = next_id
            names[next_id] = side.get(v, f"{p.stem}_{v}")
            next_id += 1
    present = set(int(v) for v in np.unique(out)) - {0}
    for i in list(names):
        if i not in present:  # fully covered by a later file
            del names[i]
    return out, names


# ----------------------------------------------------------------------------------------------
# The observation
# ----------------------------------------------------------------------------------------------


def build_observation(
    rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray | None, instruction: str,
    instance_masks: np.ndarray | None = None, instance_names: dict[int, str] | None = None,
    *, backend: str = BACKEND,
) -> Observation:
    """An `Observation` from arrays (sizes checked); no extrinsics means camera-framed (identity)."""
    H, W = rgb.shape[:2]
    if depth.shape != (H, W):
        raise SceneImportError("depth", "size",
                               f"depth is {depth.shape[1]}x{depth.shape[0]} but the RGB image is {W}x{H}")
    masks = np.zeros((H, W), np.int32) if instance_masks is None else np.asarray(instance_masks, np.int32)
    if masks.shape != (H, W):
        raise SceneImportError("masks", "size",
                               f"masks are {masks.shape[1]}x{masks.shape[0]} but the RGB image is {W}x{H}")
    if not instruction or not instruction.strip():
        raise SceneImportError("--instruction", "instruction", "an empty instruction; say what the robot should do")
    T = np.eye(4) if T_world_cam is None else np.asarray(T_world_cam, np.float64)
    camera = Camera(K=np.asarray(K, np.float64), T_world_cam=T, width=int(W), height=int(H))
    return Observation(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), depth=np.asarray(depth, np.float32),
                       camera=camera, instruction=instruction.strip(), instance_masks=masks,
                       instance_names=dict(instance_names or {}), backend=backend, task="")


def load_scene(
    rgb: str | Path, depth: str | Path, intrinsics: str | Path, instruction: str, *,
    depth_format: str = "png-mm", size: str | tuple[int, int] | None = None,
    extrinsics: str | Path | None = None, masks: Sequence[str | Path] = (),
) -> SceneFiles:
    """Read and validate every file of a scene; returns the observation and how it was read."""
    rgb_path, depth_path = Path(rgb), Path(depth)
    image = read_rgb(rgb_path)
    H, W = image.shape[:2]
    wh = parse_size(size)
    if wh is not None and wh != (W, H):
        raise SceneImportError("--size", "size", f"{wh[0]}x{wh[1]} disagrees with the RGB image {rgb_path} ({W}x{H})")
    d = read_depth(depth_path, depth_format, wh)
    if d.shape != (H, W):
        raise SceneImportError(depth_path, "size", f"depth is {d.shape[1]}x{d.shape[0]} but the RGB image {rgb_path} "
                               f"is {W}x{H}; they must be registered to the same pixels")
    K = read_intrinsics(intrinsics, W, H)
    T = read_extrinsics(extrinsics) if extrinsics is not None else None
    inst, names = read_masks(masks, W, H) if masks else (None, None)
    obs = build_observation(image, d, K, T, instruction, inst, names)
    return SceneFiles(observation=obs, camera_framed=T is None, mask_files=tuple(str(m) for m in masks),
                      depth_format=depth_format)


class ImportedScene:
    """An observation read from files before the trial started (`load_scene`), as the stage's source."""

    def __init__(self, observation: Observation) -> None:
        self.observation = observation
        self.name = observation.backend

    def observe(self, ctx: StageContext | None = None) -> Observation:
        """The imported observation, as it was read."""
        return self.observation


def depth_points(obs: Observation) -> np.ndarray:
    """(P, 3) world points of every valid depth pixel (finite, > 0), back-projected with the camera."""
    d = np.asarray(obs.depth)
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    pts = backproject(np.stack([u, v], axis=1).astype(np.float64), d[v, u].astype(np.float64), obs.camera)
    return pts[np.all(np.isfinite(pts), axis=1)]
