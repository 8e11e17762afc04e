"""Imported 2D tracks (CoTracker-style) as the tracking stage's backend: `ImportedTracks2D`, "import:tracks2d".

A tracker that ran elsewhere wrote, for the N rollout videos and the K keypoints (in the keypoints
stage's order), pixel tracks ``(N, T, K, 2)`` and a visibility ``(N, T, K)``: an ``.npz`` holding
``tracks`` and ``visibility`` (also CoTracker's ``pred_tracks`` / ``pred_visibility``), or a folder of
one such file per rollout (``(1, T, K, 2)`` and ``(1, T, K)`` or ``(1, T, K, 1)``, CoTracker's batch
layout). Visibility is bool, or a number thresholded at 0.5. How the arrays are fitted to the
pipeline's frames and pixels is `pipeline.tracking.import_files`. `load_tracks2d` validates a file
against the rollouts and the keypoints; the backend then serves rollout i's tracks when the stage
graph asks for them, and refuses keypoints other than the ones the tracks were imported for.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Rollout, Track2D
from pipeline.observation.files import SceneImportError
from pipeline.tracking.import_files import (
    RolloutTiming,
    fit_time,
    read_per_rollout,
    source_to_pipeline_uv,
)

NAME = "import:tracks2d"
FIELD = "2d tracks"
TRACK_KEYS = ("tracks", "pred_tracks", "uv")
VISIBILITY_KEYS = ("visibility", "pred_visibility", "visible")
# Frame 0 of a track further than this from its keypoint (median over the keypoints, pixels) is
# taken for tracks of other keypoints, or in another order.
MAX_FRAME0_OFFSET_PX = 8.0
# Keypoints moved further than this after the import are not the ones the tracks follow.
QUERY_TOL_PX = 0.5


@dataclass(frozen=True)
class ImportedTracks2D:
    """The tracking stage served from imported tracks (no tracker runs).

    Args:
        uv: (N, T, K, 2) float64 pixels of the pipeline's frames (the observation's pixels).
        visible: (N, T, K) bool.
        query_uv: (K, 2) float64 the keypoints the tracks were imported for.
    """

    uv: np.ndarray
    visible: np.ndarray
    query_uv: np.ndarray
    name: str = NAME

    def __post_init__(self) -> None:
        N, T, K = np.shape(self.visible)
        if np.shape(self.uv) != (N, T, K, 2):
            raise ValueError(f"ImportedTracks2D: uv should have shape ({N}, {T}, {K}, 2), got {np.shape(self.uv)}.")
        if np.shape(self.query_uv) != (K, 2):
            raise ValueError(f"ImportedTracks2D: query_uv should have shape ({K}, 2), got {np.shape(self.query_uv)}.")

    def track(self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext, *,
              support_mask: np.ndarray | None = None) -> Track2D:
        """Rollout `rollout.index`'s imported tracks; the queries must be the keypoints they were imported for."""
        check_queries(self.name, self.query_uv, query_uv)
        i = check_rollout(self.name, self.visible.shape, int(rollout.index), int(rollout.frames.shape[0]))
        fb_error = np.full(self.visible.shape[1:], np.nan)  # no forward-backward check was made here
        fb_error[0] = 0.0
        ctx.progress(1.0, f"imported tracks of rollout {i}")
        return Track2D(rollout=i, uv=np.array(self.uv[i], dtype=np.float64), visible=np.array(self.visible[i], bool),
                       fb_error=fb_error, backend=self.name)

    def arrays(self) -> dict[str, np.ndarray]:
        """What the session stores (`from_arrays` reads it back)."""
        return {"uv": self.uv, "visible": self.visible, "query_uv": self.query_uv}

    @classmethod
    def from_arrays(cls, arrays) -> ImportedTracks2D:
        """The backend from what `arrays` gave (an .npz as loaded)."""
        return cls(uv=np.asarray(arrays["uv"], np.float64), visible=np.asarray(arrays["visible"], bool),
                   query_uv=np.asarray(arrays["query_uv"], np.float64))


def check_rollout(name: str, shape: tuple[int, ...], rollout: int, frames: int | None = None) -> int:
    """`rollout` when imported tracks of `shape` (N, T, ...) hold it, at `frames` frames if given; else raise
    ValueError saying what the import holds."""
    N, T = shape[:2]
    if not 0 <= rollout < N:
        raise ValueError(f"{name}: no tracks for rollout {rollout} (the import holds {N} rollouts)")
    if frames is not None and frames != T:
        raise ValueError(f"{name}: rollout {rollout} has {frames} frames, the imported tracks {T}; import "
                         f"them again for this frame count")
    return int(rollout)


def check_queries(name: str, imported: np.ndarray, query_uv: np.ndarray) -> None:
    """Raise ValueError when the keypoints asked for are not the ones the tracks were imported for."""
    q = np.asarray(query_uv, dtype=np.float64)
    if q.shape != imported.shape:
        raise ValueError(f"{name}: the tracks were imported for K = {imported.shape[0]} keypoints; the keypoints "
                         f"stage now has {q.shape[0]} (edited?): import tracks of the edited keypoints")
    moved = np.linalg.norm(q - imported, axis=1)
    if moved.size and float(moved.max()) > QUERY_TOL_PX:
        k = int(np.argmax(moved))
        raise ValueError(f"{name}: keypoint {k} moved {moved[k]:.1f} px since the tracks were imported (edited?): "
                         f"import tracks of the edited keypoints")


def load_tracks2d(path: str | Path, timings: Sequence[RolloutTiming], query_uv: np.ndarray,
                  size: tuple[int, int]) -> tuple[ImportedTracks2D, dict]:
    """Read and validate imported 2D tracks against the rollouts and the keypoints.

    Args:
        path: the .npz (or a folder of per-rollout .npz / .npy).
        timings: how each video was fitted (`rollout_timings`), by rollout index.
        query_uv: (K, 2) the keypoints stage's keypoints, in its order.
        size: (W, H) of the observation.

    Returns:
        (the backend, what the session records about the import: time rule, frame-0 offsets).

    Raises:
        SceneImportError naming the file, the array and what was expected.
    """
    path = Path(path)
    names = [t.name for t in timings]
    per = read_per_rollout(path, FIELD, {"tracks": TRACK_KEYS, "visibility": VISIBILITY_KEYS},
                           {"tracks": 3, "visibility": 2}, names)
    q = np.asarray(query_uv, dtype=np.float64)
    K = q.shape[0]
    W, H = size
    uvs, vis, rules, offsets = [], [], [], []
    for timing, arrays in zip(timings, per):
        tracks, visibility = arrays["tracks"], arrays["visibility"]
        where = f"rollout {timing.name!r}"
        if tracks.shape[-1] != 2:
            raise SceneImportError(path, f"{FIELD}: tracks", f"{where}: last axis {tracks.shape[-1]}; expected 2 (u, v) "
                                   f"pixels")
        if tracks.shape[1] != K:
            raise SceneImportError(path, f"{FIELD}: tracks", f"{where}: {tracks.shape[1]} keypoints; expected K = {K}, "
                                   f"the keypoints stage's (in its order)")
        if visibility.shape != tracks.shape[:2]:
            raise SceneImportError(path, f"{FIELD}: visibility", f"{where}: shape {visibility.shape}; expected "
                                   f"{tracks.shape[:2]} (T, K) like the tracks")
        if not np.issubdtype(tracks.dtype, np.number) or not np.isfinite(tracks).all():
            raise SceneImportError(path, f"{FIELD}: tracks", f"{where}: non-finite or non-numeric pixels; expected "
                                   f"finite numbers everywhere (mark lost points in the visibility)")
        if visibility.dtype != bool:
            if not np.issubdtype(visibility.dtype, np.number) or not np.isfinite(visibility).all():
                raise SceneImportError(path, f"{FIELD}: visibility", f"{where}: expected bool or finite numbers")
            visibility = visibility > 0.5
        tracks, rule = fit_time(tracks, timing, path, f"{FIELD}: tracks")
        visibility, _ = fit_time(visibility, timing, path, f"{FIELD}: visibility")
        uv = source_to_pipeline_uv(tracks, timing)
        inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= H - 0.5)
        if K and not inside[0].all():
            k = int(np.flatnonzero(~inside[0])[0])
            raise SceneImportError(path, f"{FIELD}: tracks", f"{where}: keypoint {k} starts at ({uv[0, k, 0]:.1f}, "
                                   f"{uv[0, k, 1]:.1f}), outside the {W}x{H} image; expected pixels of the source "
                                   f"video (u = column, v = row)")
        offset = float(np.median(np.linalg.norm(uv[0] - q, axis=1))) if K else 0.0
        if offset > MAX_FRAME0_OFFSET_PX:
            raise SceneImportError(path, f"{FIELD}: tracks", f"{where}: frame 0 is a median {offset:.1f} px from the "
                                   f"keypoints (more than {MAX_FRAME0_OFFSET_PX:g}); expected tracks that start at the "
                                   f"keypoints stage's keypoints, in its order")
        uvs.append(uv)
        vis.append(visibility & inside)
        rules.append(rule)
        offsets.append(round(offset, 3))
    backend = ImportedTracks2D(uv=np.stack(uvs), visible=np.stack(vis), query_uv=q)
    return backend, {"time": rules, "frame0_offset_px": offsets}
