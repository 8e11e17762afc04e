"""Video generators (`pipeline.rollouts.base.VideoGenerator`) that are not the embedded tabletop.

`FolderVideos` reads rollouts that a video generative model wrote elsewhere: every video file of a
folder, in natural sort order (``r2`` before ``r10``). Each is resampled to the pipeline's frames:

- in time: T frames at the indices ``floor(linspace(0, n_src - 1, T) + 0.5)`` (evenly spread, halves
  rounded up; a shorter video repeats frames); the output fps keeps the clip's duration,
  ``fps_src * (T - 1) / (n_src - 1)``;
- in space: centre-cropped to the observation's aspect ratio, then resized to the observation size
  (area averaging when shrinking, bilinear when enlarging).

**Assumption**: the videos were generated from the observation image (image-to-video), so they show
the same view: the crop and resize map them back onto the observation's pixels and K is unchanged.
For a video of another view use `adjust_K` with its own intrinsics. How every video was resampled
(source fps and frame count, chosen indices, crop box, scale) is in `FolderVideos.last_resampling`
(a JSON-able dict that the import stores in the session); `resample_plan` / `apply_plan` are the
same steps for any stack of frames (the depth files of `pipeline.depth.files` use them too).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from pipeline.core.context import StageContext
from pipeline.observation.files import SceneImportError
from pipeline.core.types import Observation, Rollout, RolloutSet

VIDEO_EXTENSIONS: tuple[str, ...] = (".mp4", ".avi", ".webm", ".mov", ".mkv")
DEFAULT_FPS = 16.0  # when a container does not say


def natural_key(path: Path) -> list:
    """Sort key: digit runs compare as numbers (``r2`` < ``r10``)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


# ----------------------------------------------------------------------------------------------
# Resampling in time and space
# ----------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------
# Reading videos
# ----------------------------------------------------------------------------------------------


def probe_video(path: str | Path) -> dict[str, Any]:
    """Frame count (by decoding), fps and size of a video file; raises SceneImportError if unusable."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        raise SceneImportError(path, "video", "an empty file" if path.is_file() else "no such file")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise SceneImportError(path, "video", "OpenCV could not open it (unsupported or corrupt; "
                                   f"expected one of {', '.join(VIDEO_EXTENSIONS)})")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        n, shape = 0, None
        while cap.grab():
            if shape is None:
                ok, frame = cap.retrieve()
                if not ok or frame is None:
                    break
                shape = frame.shape
            n += 1
    finally:
        cap.release()
    if n == 0 or shape is None:
        raise SceneImportError(path, "video", "holds no decodable frame (an empty or unreadable video)")
    if n < 2:
        raise SceneImportError(path, "video", "holds a single frame; a rollout needs at least 2")
    return {"file": path.name, "source_frames": n, "source_fps": fps if np.isfinite(fps) and fps > 0 else None,
            "source_size": [int(shape[1]), int(shape[0])]}


def read_video_frames(path: str | Path, indices: Sequence[int], plan: dict[str, Any] | None = None) -> np.ndarray:
    """RGB frames at `indices` (in any order, repeats allowed), cropped/resized by `plan` if given."""
    path = Path(path)
    wanted = sorted(set(int(i) for i in indices))
    got: dict[int, np.ndarray] = {}
    cap = cv2.VideoCapture(str(path))
    try:
        i = 0
        for target in wanted:
            while i < target:
                if not cap.grab():
                    break
                i += 1
            ok, bgr = cap.read()
            if not ok:
                break
            i += 1
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            got[target] = crop_resize(rgb, plan) if plan is not None else rgb
    finally:
        cap.release()
    missing = [j for j in wanted if j not in got]
    if missing:
        raise SceneImportError(path, "video", f"frame {missing[0]} could not be decoded ({len(got)} of "
                               f"{len(wanted)} wanted frames read)")
    return np.stack([got[int(j)] for j in indices]).astype(np.uint8, copy=False)


class FolderVideos:
    """Rollouts from a folder of video files (mp4, avi, webm, mov, mkv), resampled to the observation.

    Args:
        folder: the folder; every file with a video extension is one rollout, in natural sort order.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.name = f"folder:{self.folder.name}"
        self.last_resampling: dict[str, Any] | None = None

    def files(self) -> list[Path]:
        """The video files, in natural sort order; raises SceneImportError if there are none."""
        if not self.folder.is_dir():
            raise SceneImportError(self.folder, "rollouts", "no such folder (expected a folder of video files)")
        files = sorted((p for p in self.folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS),
                       key=natural_key)
        if not files:
            raise SceneImportError(self.folder, "rollouts", f"no video file ({', '.join(VIDEO_EXTENSIONS)})")
        return files

    def probe(self) -> list[dict[str, Any]]:
        """Open and count every video (validates the folder without resampling anything)."""
        return [probe_video(p) for p in self.files()]

    def generate(self, observation: Observation, n: int, t: int, seed: int, ctx: StageContext) -> RolloutSet:
        """The first `n` videos (all of them if fewer), each resampled to `t` frames of the observation size.

        `seed` is recorded but changes nothing: the videos are what they are.
        """
        files = self.files()[: max(int(n), 0)]
        H, W = observation.rgb.shape[:2]
        rollouts, records = [], []
        from pipeline.core.video import decode_mp4, encode_mp4

        for i, path in enumerate(files):
            ctx.check()
            info = probe_video(path)
            plan = resample_plan(info["source_frames"], tuple(info["source_size"]), t, (W, H))
            frames = read_video_frames(path, plan["indices"], plan)
            src_fps = info["source_fps"]
            fps = DEFAULT_FPS if src_fps is None else src_fps * (t - 1) / (info["source_frames"] - 1)
            data = encode_mp4(frames, fps)
            rollouts.append(Rollout(index=i, frames=decode_mp4(data), fps=float(fps), backend=self.name,
                                    video_mp4=data))
            records.append({"index": i, **info, **plan, "fps": float(fps)})
            ctx.progress((i + 1) / len(files), f"read {path.name} ({i + 1}/{len(files)})")
        self.last_resampling = {
            "backend": self.name, "folder": str(self.folder.resolve()), "n_requested": int(n),
            "n_found": len(self.files()), "t": int(t), "size": [int(W), int(H)], "seed": int(seed),
            "assumption": "videos generated from the observation image (same view): cropped to its aspect and "
                          "resized onto its pixels; K unchanged",
            "videos": records,
        }
        return RolloutSet(rollouts=tuple(rollouts), backend=self.name, seed=int(seed))
