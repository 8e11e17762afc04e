"""Video depth from files (a `pipeline.depth.base.VideoDepth`): depth that a model computed elsewhere.

The folder holds one entry per rollout, in the videos' natural sort order or matched by name:

- a sub-folder of per-frame files (``.npy`` / ``.npz`` float arrays, or 16-bit ``.png`` in millimetres), or
- one ``(T, H, W)`` ``.npy`` or ``.npz`` file.

An ``.npz`` is read at its key ``depth`` (`NPZ_KEY`), or at its only array when it holds one; anything
else is refused naming the keys it has. `FileDepth.probe` opens an entry and checks its shape without
resampling (what the import validates with before a session is written).

Each entry is resampled exactly like the videos (`pipeline.rollouts.folder.resample_plan`: time indices
over its own frame count, centre crop to the rollout's aspect, resize to the rollout's size, here with
nearest-neighbour so that depth edges are not blended). When the depth has the source video's frame
count and size, that is the very resampling the video went through. Values are returned as they are
(metres, or a model's relative depth): the depth stage fits alpha, beta to the observation anyway.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import Rollout
from pipeline.observation.files import SceneImportError
from pipeline.rollouts.frames import crop_resize, natural_key, resample_plan

FRAME_EXTENSIONS = (".npy", ".npz", ".png")
STACK_EXTENSIONS = (".npy", ".npz")
NPZ_KEY = "depth"


def read_npz(path: Path) -> np.ndarray:
    """The depth array of an .npz: its `NPZ_KEY` array, or its only one."""
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = list(z.files)
            if NPZ_KEY in keys:
                return np.asarray(z[NPZ_KEY])
            if len(keys) == 1:
                return np.asarray(z[keys[0]])
    except (ValueError, OSError, EOFError) as e:
        raise SceneImportError(path, "depth", f"not a readable .npz ({e})") from None
    raise SceneImportError(path, "depth", f"no array named {NPZ_KEY!r} and {len(keys)} arrays "
                           f"({', '.join(keys) or 'none'}); expected {NPZ_KEY!r} or a single array")


class FileDepth:
    """Per-rollout depth maps from files.

    Args:
        folder: one entry (sub-folder or .npy) per rollout.
        order: entry names (stems) by rollout index, e.g. the video file stems; default: the entries in
            natural sort order.
        png_scale: metres per unit of a 16-bit PNG (default millimetres).
    """

    def __init__(self, folder: str | Path, *, order: Sequence[str] | None = None, png_scale: float = 1e-3) -> None:
        self.folder = Path(folder)
        self.order = None if order is None else [str(s) for s in order]
        self.png_scale = float(png_scale)
        self.name = f"files:{self.folder.name}"
        self.last_plans: dict[int, dict[str, Any]] = {}

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "FileDepth":
        """`--depth files:DIR`: the depth files in DIR, in natural sort order."""
        return cls(arg)

    def entries(self) -> list[Path]:
        """The folder's per-rollout entries (sub-folders and .npy files), in natural sort order."""
        if not self.folder.is_dir():
            raise SceneImportError(self.folder, "rollout depth", "no such folder")
        out = [p for p in self.folder.iterdir()
               if (p.is_dir() and not p.name.startswith(".")) or (p.is_file() and p.suffix.lower() in STACK_EXTENSIONS)]
        if not out:
            raise SceneImportError(self.folder, "rollout depth", "no entry: expected one sub-folder of per-frame "
                                   ".npy/.npz/.png files or one (T, H, W) .npy/.npz per rollout")
        return sorted(out, key=natural_key)

    def entry(self, index: int) -> Path:
        """The file or folder holding rollout `index`'s depth."""
        entries = self.entries()
        if self.order is not None:
            if not 0 <= index < len(self.order):
                raise SceneImportError(self.folder, "rollout depth", f"no name for rollout {index}")
            stem = self.order[index]
            for p in entries:
                if p.stem == stem or p.name == stem:
                    return p
            raise SceneImportError(self.folder, "rollout depth", f"no entry named {stem!r} (a folder, {stem}.npy or "
                                   f"{stem}.npz) "
                                   f"for rollout {index}")
        if not 0 <= index < len(entries):
            raise SceneImportError(self.folder, "rollout depth", f"rollout {index}: only {len(entries)} entries")
        return entries[index]

    def _frame_files(self, folder: Path) -> list[Path]:
        files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in FRAME_EXTENSIONS),
                       key=natural_key)
        if not files:
            raise SceneImportError(folder, "rollout depth", "no per-frame .npy, .npz or .png file")
        return files

    def _read_frame(self, path: Path) -> np.ndarray:
        ext = path.suffix.lower()
        if ext in STACK_EXTENSIONS:
            if ext == ".npz":
                a = np.squeeze(read_npz(path))
            else:
                try:
                    a = np.squeeze(np.load(path, allow_pickle=False))
                except (ValueError, OSError) as e:
                    raise SceneImportError(path, "depth", f"not a readable .npy ({e})") from None
            if not np.issubdtype(a.dtype, np.number):
                raise SceneImportError(path, "depth", f"not numbers ({a.dtype})")
            if a.ndim != 2:
                raise SceneImportError(path, "depth", f"expected an (H, W) array, got {a.shape}")
            return a.astype(np.float32)
        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if a is None or a.dtype != np.uint16 or a.ndim != 2:
            raise SceneImportError(path, "depth", "expected a single-channel 16-bit PNG")
        return a.astype(np.float32) * self.png_scale

    def _stack(self, src: Path) -> np.ndarray:
        """A per-rollout (T, H, W) .npy (memory-mapped) or .npz."""
        if src.suffix.lower() == ".npz":
            stack = read_npz(src)
        else:
            try:
                stack = np.load(src, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError) as e:
                raise SceneImportError(src, "depth", f"not a readable .npy ({e})") from None
        if stack.ndim != 3 or not np.issubdtype(stack.dtype, np.number):
            raise SceneImportError(src, "depth", f"expected a (T, H, W) array of numbers, got {stack.shape} "
                                   f"{stack.dtype}")
        if stack.shape[0] < 1:
            raise SceneImportError(src, "depth", "holds no frame")
        return stack

    def probe(self, index: int) -> dict[str, Any]:
        """Rollout `index`'s entry opened and checked (frame count and size), nothing resampled."""
        src = self.entry(index)
        if src.is_dir():
            files = self._frame_files(src)
            first = self._read_frame(files[0])
            return {"entry": src.name, "frames": len(files), "size": [int(first.shape[1]), int(first.shape[0])]}
        stack = self._stack(src)
        return {"entry": src.name, "frames": int(stack.shape[0]), "size": [int(stack.shape[2]), int(stack.shape[1])]}

    def estimate(self, rollout: Rollout, ctx: StageContext) -> np.ndarray:
        """(T, H, W) float32 depth of `rollout`, resampled onto its frames; 0 where unknown."""
        T, H, W = rollout.frames.shape[:3]
        src = self.entry(rollout.index)
        if src.is_dir():
            files = self._frame_files(src)
            first = self._read_frame(files[0])
            plan = resample_plan(len(files), (first.shape[1], first.shape[0]), T, (W, H))
            out = []
            for j, i in enumerate(plan["indices"]):
                ctx.check()
                d = self._read_frame(files[i])
                if d.shape != first.shape:
                    raise SceneImportError(files[i], "size", f"{d.shape[1]}x{d.shape[0]}, but {files[0].name} is "
                                           f"{first.shape[1]}x{first.shape[0]}")
                out.append(crop_resize(d, plan, nearest=True))
                ctx.progress((j + 1) / T, f"depth frame {j + 1}/{T}")
            depth = np.stack(out)
        else:
            stack = self._stack(src)
            plan = resample_plan(stack.shape[0], (stack.shape[2], stack.shape[1]), T, (W, H))
            depth = np.stack([crop_resize(np.asarray(stack[i], dtype=np.float32), plan, nearest=True)
                              for i in plan["indices"]])
        self.last_plans[rollout.index] = {"entry": src.name, **plan}
        depth = depth.astype(np.float32, copy=False)
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
