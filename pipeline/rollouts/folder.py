"""A folder of rollout videos that a video generative model wrote elsewhere (`FolderVideos`).

Every video file of the folder, in natural sort order (``r2`` before ``r10``), is fitted to the
observation by the rule of `pipeline.rollouts.frames` (T evenly spread frames, centre crop to the
observation's aspect, resize; K unchanged because the videos were generated from the observation
image). How every video was resampled (source fps and frame count, chosen indices, crop box, scale)
is in `FolderVideos.last_resampling`, a JSON-able dict that the import stores in the session.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import Observation, Rollout, RolloutSet
from pipeline.core.video import decode_mp4, encode_mp4
from pipeline.observation.files import SceneImportError
from pipeline.rollouts.frames import DEFAULT_FPS, VIDEO_EXTENSIONS, crop_resize, natural_key, resample_plan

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

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "FolderVideos":
        """`--video folder:DIR`: the videos in DIR."""
        return cls(arg)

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
