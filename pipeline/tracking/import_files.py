"""Per-rollout arrays that a pipeline wrote elsewhere (tracks, scores), read and fitted to the rollouts.

An imported array belongs to the rollout videos of `pipeline.rollouts.folder.FolderVideos`, which are
resampled to the pipeline's T frames (`pipeline.rollouts.frames.resample_plan`). Each rollout's
`RolloutTiming` says how its video was fitted; an imported array is fitted the same way:

- in time: an array of T frames (the pipeline's frame count) is taken as it is (it must have been
  resampled at the same source indices); one of the video's own frame count is picked at the video's
  source indices (the ones `import/rollouts.json` records); any other length is refused;
- in space (pixel tracks only): coordinates are in the source video's pixels and go through the
  video's crop box and scale (OpenCV's pixel-centre convention, `source_to_pipeline_uv`); for a video
  of the observation's size, the usual image-to-video case, that is the identity.

Files: one array file for all rollouts (leading axis N, in the videos' natural order), or a folder of
one file per rollout (matched to the video stems by name when every video has one, else in natural
order), each file's leading axis optionally a batch of 1 (CoTracker's ``(1, T, K, 2)``). Every problem
raises `SceneImportError(file, field, message)`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.observation.files import SceneImportError
from pipeline.rollouts.frames import natural_key, resample_plan

ARRAY_EXTENSIONS = (".npz", ".npy")


@dataclass(frozen=True)
class RolloutTiming:
    """How one rollout video was fitted to the pipeline's frames and pixels."""

    name: str  # the video's file stem (what per-rollout files and JSON keys are matched to)
    source_frames: int  # the video's own frame count
    indices: tuple[int, ...]  # (T,) source frame of each pipeline frame
    crop_box: tuple[int, int, int, int]  # x0, y0, x1, y1 in source pixels
    scale: tuple[float, float]  # pipeline pixels per cropped source pixel

    @property
    def frames(self) -> int:
        """T, the pipeline's frame count."""
        return len(self.indices)


def rollout_timings(probes: Sequence[dict[str, Any]], t: int, size: tuple[int, int]) -> list[RolloutTiming]:
    """The timing of every video `FolderVideos.probe()` found, resampled to `t` frames of `size` (W, H)."""
    out = []
    for p in probes:
        plan = resample_plan(int(p["source_frames"]), tuple(p["source_size"]), int(t), size)
        out.append(RolloutTiming(name=Path(p["file"]).stem, source_frames=int(p["source_frames"]),
                                 indices=tuple(int(i) for i in plan["indices"]),
                                 crop_box=tuple(int(x) for x in plan["crop_box"]),
                                 scale=(float(plan["scale"][0]), float(plan["scale"][1]))))
    return out


def fit_time(array: np.ndarray, timing: RolloutTiming, file: str | Path, field: str) -> tuple[np.ndarray, str]:
    """`array` (T_file, ...) at the pipeline's T frames, and how ("as-is" or "source-indices")."""
    n = int(array.shape[0])
    if n == timing.frames:
        return array, "as-is"
    if n == timing.source_frames:
        return array[list(timing.indices)], "source-indices"
    raise SceneImportError(file, field, f"rollout {timing.name!r}: {n} frames; expected T = {timing.frames} "
                           f"(resampled like the video) or the video's own {timing.source_frames} frames")


def source_to_pipeline_uv(uv: np.ndarray, timing: RolloutTiming) -> np.ndarray:
    """(..., 2) source-video pixels -> the pipeline's (observation) pixels: the video's crop, then its scale."""
    x0, y0 = timing.crop_box[:2]
    sx, sy = timing.scale
    out = np.array(uv, dtype=np.float64, copy=True)
    out[..., 0] = (out[..., 0] - x0 + 0.5) * sx - 0.5
    out[..., 1] = (out[..., 1] - y0 + 0.5) * sy - 0.5
    return out


def _load(path: Path, field: str) -> dict[str, np.ndarray]:
    """The arrays of one .npz (by key) or .npy (key "")."""
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as z:
                return {k: np.asarray(z[k]) for k in z.files}
        return {"": np.asarray(np.load(path, allow_pickle=False))}
    except (ValueError, OSError, EOFError) as e:
        raise SceneImportError(path, field, f"not a readable {path.suffix or 'array'} file ({e})") from None


def _pick(arrays: dict[str, np.ndarray], keys: Sequence[str], path: Path, field: str,
          required: bool) -> np.ndarray | None:
    """The first of `keys` that `arrays` (an .npz's) holds; None (or an error when `required`) if none."""
    for k in keys:
        if k in arrays:
            return arrays[k]
    if required:
        raise SceneImportError(path, field, f"no array named {' or '.join(repr(k) for k in keys)} "
                               f"(the file has: {', '.join(sorted(arrays)) or 'nothing'})")
    return None


def _entries(folder: Path, names: Sequence[str], field: str) -> list[Path]:
    files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in ARRAY_EXTENSIONS),
                   key=natural_key)
    if not files:
        raise SceneImportError(folder, field, "no .npz or .npy file (expected one per rollout)")
    by_stem = {p.stem: p for p in files}
    if all(n in by_stem for n in names):
        return [by_stem[n] for n in names]
    if len(files) != len(names):
        raise SceneImportError(folder, field, f"{len(files)} files for {len(names)} rollouts (expected one "
                               f"per video, named like the videos, e.g. {names[0]}.npz, or in the same order)")
    return files


def read_per_rollout(path: str | Path, field: str, fields: dict[str, tuple[str, ...]], ndims: dict[str, int],
                     names: Sequence[str], optional: Sequence[str] = ()) -> list[dict[str, np.ndarray]]:
    """Per rollout, the named arrays of a tracks file (or folder), each without the rollout / batch axis.

    Args:
        path: one .npz/.npy for all rollouts (leading axis N) or a folder of one file per rollout.
        field: what the file is, for errors ("2d tracks").
        fields: array name -> the keys it may be stored under, the first field being the main one
            (what a .npy holds).
        ndims: array name -> its ndim for one rollout (e.g. tracks (T, K, 2): 3).
        names: the video stems, by rollout index.
        optional: array names that may be missing (their entry is then absent).
    """
    path = Path(path)
    main = next(iter(fields))
    if path.is_dir():
        per_file = [(p, _load(p, field)) for p in _entries(path, names, field)]
        batched = False
    elif path.is_file():
        if path.suffix.lower() not in ARRAY_EXTENSIONS:
            raise SceneImportError(path, field, f"expected a .npz or .npy file (or a folder of them), got "
                                   f"{path.suffix or 'no extension'}")
        per_file = [(path, _load(path, field))]
        batched = True
    else:
        raise SceneImportError(path, field, "no such file or folder")
    out: list[dict[str, np.ndarray]] = []
    for p, arrays in per_file:
        got: dict[str, np.ndarray] = {}
        for name, keys in fields.items():
            if "" in arrays:
                if name != main and name not in optional:
                    raise SceneImportError(p, field, f"a .npy holds one array ({main}); {name} is needed too: give an "
                                           f".npz with {keys[0]!r} beside {fields[main][0]!r}")
                a = arrays[""] if name == main else None
            else:
                a = _pick(arrays, keys, p, field, required=name not in optional)
            if a is None:
                continue
            nd = ndims[name]
            lead = 1 if batched else 0
            if name != main and a.shape[-1:] == (1,) and (a.ndim == nd + lead + 1 and (batched or a.shape[0] != 1)
                                                          or a.ndim == nd + 2):
                a = a[..., 0]  # visibility as (T, K, 1), the layout CoTracker's README shows
            if batched:
                if a.ndim != nd + 1:
                    raise SceneImportError(p, f"{field}: {name}", f"shape {a.shape}: expected {nd + 1} axes "
                                           f"(N = {len(names)} rollouts, then {_axes(name, nd)})")
                if a.shape[0] != len(names):
                    raise SceneImportError(p, f"{field}: {name}", f"{a.shape[0]} rollouts (axis 0 of {a.shape}); "
                                           f"expected N = {len(names)}, one per video in --rollouts")
            else:
                if a.ndim == nd + 1 and a.shape[0] == 1:  # CoTracker's batch axis
                    a = a[0]
                if a.ndim != nd:
                    raise SceneImportError(p, f"{field}: {name}", f"shape {a.shape}: expected {_axes(name, nd)} "
                                           f"(or with a leading batch axis of 1)")
                a = a[None]
            got[name] = a
        out.append(got)
    if batched:
        arrays = out[0]
        return [{k: v[i] for k, v in arrays.items()} for i in range(len(names))]
    return [{k: v[0] for k, v in d.items()} for d in out]


def _axes(name: str, nd: int) -> str:
    return {2: "(T, K)", 3: "(T, K, 2 or 3)"}.get(nd, f"{nd} axes")
