"""Rollout frames as the pipeline consumes them, whatever made them.

Every video backend (a folder of files, Wan image-to-video, an external command) fits its frames to
the observation by the same rule:

- in time: T frames at the indices ``floor(linspace(0, n_src - 1, T) + 0.5)`` (evenly spread, halves
  rounded up; a shorter video repeats frames); the output fps keeps the clip's duration,
  ``fps_src * (T - 1) / (n_src - 1)``;
- in space: centre-cropped to the observation's aspect ratio, then resized to the observation size
  (area averaging when shrinking, bilinear when enlarging).

The videos are assumed to show the observation's view (image-to-video), so K is unchanged; for a
video of another view `adjust_K` gives its intrinsics. `resample_plan` / `apply_plan` are the steps
for any stack of frames (the depth files of `pipeline.depth.files` use them too). A rollout's frames
are always the decoded frames of its stored mp4 (`make_rollout`).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from pipeline.core.types import Rollout
from pipeline.core.video import decode_mp4, encode_mp4

VIDEO_EXTENSIONS: tuple[str, ...] = (".mp4", ".avi", ".webm", ".mov", ".mkv")
DEFAULT_FPS = 16.0  # when a container does not say


def natural_key(path: Path) -> list:
    """Sort key: digit runs compare as numbers (``r2`` < ``r10``)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def resample_plan(n_src: int, src_size: tuple[int, int], t: int, size: tuple[int, int]) -> dict[str, Any]:
    """How a clip of `n_src` frames of `src_size` (W, H) becomes `t` frames of `size` (W, H).

    Returns:
        {"source_frames", "source_size": [w, h], "indices": (t,) source frame per output frame,
         "crop_box": [x0, y0, x1, y1] (pixels of the source, x1/y1 exclusive), "scale": [sx, sy]
         (output pixels per cropped source pixel), "size": [W, H]}.
    """
    if n_src < 1:
        raise ValueError(f"resample_plan: n_src should be >= 1, got {n_src}")
    if t < 1:
        raise ValueError(f"resample_plan: t should be >= 1, got {t}")
    w0, h0 = int(src_size[0]), int(src_size[1])
    W, H = int(size[0]), int(size[1])
    indices = np.floor(np.linspace(0, n_src - 1, t) + 0.5).astype(int).tolist()
    aspect = W / H
    if w0 / h0 > aspect:  # too wide: crop the sides
        cw, ch = min(w0, max(1, int(round(h0 * aspect)))), h0
    else:  # too tall: crop top and bottom
        cw, ch = w0, min(h0, max(1, int(round(w0 / aspect))))
    x0, y0 = (w0 - cw) // 2, (h0 - ch) // 2
    return {"source_frames": int(n_src), "source_size": [w0, h0], "indices": indices,
            "crop_box": [x0, y0, x0 + cw, y0 + ch], "scale": [W / cw, H / ch], "size": [W, H]}


def crop_resize(image: np.ndarray, plan: dict[str, Any], *, nearest: bool = False) -> np.ndarray:
    """Apply a plan's crop box and resize to one image (H, W[, C])."""
    x0, y0, x1, y1 = plan["crop_box"]
    W, H = plan["size"]
    crop = np.ascontiguousarray(image[y0:y1, x0:x1])
    if crop.shape[1] == W and crop.shape[0] == H:
        return crop
    if nearest:
        interp = cv2.INTER_NEAREST
    else:
        interp = cv2.INTER_AREA if plan["scale"][0] < 1.0 and plan["scale"][1] < 1.0 else cv2.INTER_LINEAR
    return cv2.resize(crop, (W, H), interpolation=interp)


def apply_plan(frames: np.ndarray, plan: dict[str, Any], *, nearest: bool = False) -> np.ndarray:
    """(n_src, h, w[, C]) frames -> (t, H, W[, C]) by the plan's indices, crop box and scale."""
    return np.stack([crop_resize(frames[i], plan, nearest=nearest) for i in plan["indices"]])


def adjust_K(K: np.ndarray, crop_box: Sequence[float], scale: float | Sequence[float]) -> np.ndarray:
    """Intrinsics of an image cropped to `crop_box` = (x0, y0, x1, y1) and then scaled by `scale`.

    Uses OpenCV's resize convention (pixel centres: x' = (x + 0.5) * s - 0.5), so a point that projects
    to (u, v) in the source lands at the resized pixel the returned K projects it to.

    Args:
        K: (3, 3) intrinsics of the source image.
        crop_box: the crop, source pixels; only x0, y0 matter.
        scale: s or (sx, sy), output pixels per source pixel.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"adjust_K: K should have shape (3, 3), got {K.shape}.")
    sx, sy = (float(scale), float(scale)) if np.isscalar(scale) else (float(scale[0]), float(scale[1]))
    x0, y0 = float(crop_box[0]), float(crop_box[1])
    A = np.array([[sx, 0.0, 0.5 * sx - 0.5 - sx * x0], [0.0, sy, 0.5 * sy - 0.5 - sy * y0], [0.0, 0.0, 1.0]])
    return A @ K


def fit_to_observation(frames: np.ndarray, t: int, height: int, width: int) -> np.ndarray:
    """(F, h, w, 3) generated frames -> (t, height, width, 3): the rule every video backend shares
    (`resample_plan`: evenly spaced frames, centre crop to the observation's
    aspect, then resize)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or len(frames) < 1:
        raise ValueError(f"frames should have shape (F, H, W, 3) with F >= 1, got {frames.shape}.")
    plan = resample_plan(len(frames), (frames.shape[2], frames.shape[1]), t, (width, height))
    return apply_plan(frames, plan)


def resample_frames(frames: np.ndarray, t: int) -> np.ndarray:
    """(F, H, W, 3) -> (t, H, W, 3): frames at t evenly spaced times over the clip (nearest frame)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or len(frames) < 1:
        raise ValueError(f"frames should have shape (F, H, W, 3) with F >= 1, got {frames.shape}.")
    return fit_to_observation(frames, t, frames.shape[1], frames.shape[2])


def to_uint8(frames: np.ndarray) -> np.ndarray:
    """Float frames in [0, 1] (diffusers' "np" output) or uint8 -> uint8."""
    frames = np.asarray(frames)
    if frames.dtype == np.uint8:
        return frames
    return np.clip(np.rint(frames.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)


def make_rollout(index: int, frames: np.ndarray, fps: float, backend: str) -> Rollout:
    """A rollout whose frames are exactly the decoded frames of its stored mp4."""
    mp4 = encode_mp4(np.ascontiguousarray(frames), fps)
    return Rollout(index=index, frames=decode_mp4(mp4), fps=float(fps), backend=backend, video_mp4=mp4)


def resampled_fps(native_fps: float, generated: int, t: int) -> float:
    """The frame rate that keeps the clip's duration after resampling `generated` frames to `t`."""
    if generated <= 1 or t <= 1:
        return float(native_fps)
    return float(native_fps) * (t - 1) / (generated - 1)
