"""Imported 3D keypoint tracks as the depth-and-lifting stage's output: `ImportedTracks3D`, "import:tracks3d".

A pipeline that lifted its keypoints elsewhere wrote world-frame (robot base; the camera frame for a
camera-framed import) positions in metres ``(N, T, K, 3)``, with an optional validity ``(N, T, K)``:
an ``.npz`` holding ``xyz`` (or ``tracks`` / ``tracks3d`` / ``keypoints``) and ``valid`` (or
``visibility``), a plain ``.npy`` of the positions, or a folder of one such file per rollout. Time is
fitted to the pipeline's T frames as `pipeline.tracking.import_files` says. Values must be finite where
valid; where a keypoint is not valid and has no value (nan), it holds its last value (or its first one,
before it was first seen).

The backend is both the tracker and the depth backend of the trial: the tracking stage's 2D tracks
are these positions projected into the observation camera (visible where valid, in front of the camera
and inside the image), and lifting returns the positions themselves (`pipeline.graph.lifting` asks
`track3d` instead of fitting depth). No depth is fitted, so the record's `DepthFit` says so: alpha 1,
beta 0, nan residuals, space "imported".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import DepthFit, Observation, Rollout, Track2D, Track3D
from pipeline.depth.lifting import project
from pipeline.observation.files import SceneImportError
from pipeline.tracking.import_files import RolloutTiming, fit_time, read_per_rollout
from pipeline.tracking.imported import check_queries, check_rollout

NAME = "import:tracks3d"
FIELD = "3d tracks"
XYZ_KEYS = ("xyz", "tracks", "tracks3d", "keypoints")
VALID_KEYS = ("valid", "visibility", "visible")
MAX_ABS_M = 10.0  # larger coordinates are not a tabletop in metres (millimetres?)
# Frame 0 further than this from the observation's keypoints (median, metres): another frame or order.
MAX_FRAME0_OFFSET_M = 0.05


@dataclass(frozen=True)
class ImportedTracks3D:
    """The depth-and-lifting stage (and the tracking stage's projection) served from imported 3D tracks.

    Args:
        xyz: (N, T, K, 3) float64 world positions at the pipeline's T frames, finite everywhere.
        valid: (N, T, K) bool: seen (what the file said; all True when it said nothing).
        query_uv: (K, 2) float64 the keypoints the tracks were imported for.
    """

    xyz: np.ndarray
    valid: np.ndarray
    query_uv: np.ndarray
    name: str = NAME

    def __post_init__(self) -> None:
        N, T, K = np.shape(self.valid)
        if np.shape(self.xyz) != (N, T, K, 3):
            raise ValueError(f"ImportedTracks3D: xyz should have shape ({N}, {T}, {K}, 3), got {np.shape(self.xyz)}.")
        if np.shape(self.query_uv) != (K, 2):
            raise ValueError(f"ImportedTracks3D: query_uv should have shape ({K}, 2), got {np.shape(self.query_uv)}.")

    def track(self, rollout: Rollout, query_uv: np.ndarray, ctx: StageContext, *,
              support_mask: np.ndarray | None = None, observation: Observation | None = None) -> Track2D:
        """The tracking stage: rollout i's 3D tracks projected into the observation camera."""
        if observation is None:
            raise ValueError(f"{self.name}: projecting the 3D tracks needs the observation's camera")
        check_queries(self.name, self.query_uv, query_uv)
        i = check_rollout(self.name, self.valid.shape, int(rollout.index), int(rollout.frames.shape[0]))
        T, K = self.valid.shape[1:]
        uv, z = project(self.xyz[i].reshape(-1, 3), observation.camera)
        uv, z = uv.reshape(T, K, 2), z.reshape(T, K)
        H, W = observation.rgb.shape[:2]
        inside = (z > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= H - 0.5)
        fb_error = np.full((T, K), np.nan)  # nothing was tracked in 2D
        fb_error[0] = 0.0
        ctx.progress(1.0, f"projected the imported 3D tracks of rollout {i}")
        return Track2D(rollout=i, uv=uv, visible=self.valid[i] & inside, fb_error=fb_error, backend=self.name)

    def track3d(self, rollout: int, observation: Observation) -> Track3D:
        """The depth stage: rollout i's imported 3D tracks (no depth is fitted)."""
        i = check_rollout(self.name, self.valid.shape, int(rollout))
        H, W = observation.rgb.shape[:2]
        fit = DepthFit(alpha=1.0, beta=0.0, residual_rmse=float("nan"), inlier_fraction=float("nan"),
                       residual_map=np.full((H, W), np.nan, dtype=np.float32), space="imported")
        return Track3D(rollout=i, xyz=np.array(self.xyz[i], dtype=np.float64), valid=np.array(self.valid[i], bool),
                       depth_fit=fit, backend=self.name)

    def estimate(self, rollout: Rollout, ctx: StageContext) -> np.ndarray:
        """Not available: imported 3D tracks hold no depth maps (lifting reads `track3d`)."""
        raise ValueError(f"{self.name}: imported 3D tracks hold no depth maps")

    def arrays(self) -> dict[str, np.ndarray]:
        """What the session stores (`from_arrays` reads it back)."""
        return {"xyz": self.xyz, "valid": self.valid, "query_uv": self.query_uv}

    @classmethod
    def from_arrays(cls, arrays) -> ImportedTracks3D:
        """The backend from what `arrays` gave (an .npz as loaded)."""
        return cls(xyz=np.asarray(arrays["xyz"], np.float64), valid=np.asarray(arrays["valid"], bool),
                   query_uv=np.asarray(arrays["query_uv"], np.float64))


def _hold(xyz: np.ndarray) -> np.ndarray:
    """(T, K, 3) with each keypoint's nan frames holding its last value (its first before it has one)."""
    out = np.array(xyz, dtype=np.float64, copy=True)
    for k in range(out.shape[1]):
        ok = np.flatnonzero(np.isfinite(out[:, k]).all(axis=1))
        src = ok[np.clip(np.searchsorted(ok, np.arange(out.shape[0]), side="right") - 1, 0, None)]
        out[:, k] = out[src, k]
    return out


def load_tracks3d(path: str | Path, timings: Sequence[RolloutTiming], keypoints_xyz: np.ndarray,
                  query_uv: np.ndarray) -> tuple[ImportedTracks3D, dict]:
    """Read and validate imported 3D tracks against the rollouts and the keypoints.

    Args:
        path: the .npz / .npy (or a folder of per-rollout files).
        timings: how each video was fitted (`rollout_timings`), by rollout index.
        keypoints_xyz: (K, 3) the keypoints stage's keypoints in the world, in its order.
        query_uv: (K, 2) their pixels (what the tracking stage asks for).

    Returns:
        (the backend, what the session records about the import: time rule, frame-0 offsets, held values).

    Raises:
        SceneImportError naming the file, the array and what was expected.
    """
    path = Path(path)
    names = [t.name for t in timings]
    per = read_per_rollout(path, FIELD, {"xyz": XYZ_KEYS, "valid": VALID_KEYS}, {"xyz": 3, "valid": 2}, names,
                           optional=("valid",))
    ref = np.asarray(keypoints_xyz, dtype=np.float64)
    K = ref.shape[0]
    xyzs, valids, rules, offsets, held = [], [], [], [], []
    for timing, arrays in zip(timings, per):
        xyz = arrays["xyz"]
        where = f"rollout {timing.name!r}"
        if xyz.shape[-1] != 3 or xyz.shape[1] != K:
            raise SceneImportError(path, f"{FIELD}: xyz", f"{where}: shape {xyz.shape}; expected (T, K = {K}, 3): "
                                   f"the keypoints stage's keypoints, in its order, x y z in metres")
        if not np.issubdtype(xyz.dtype, np.number):
            raise SceneImportError(path, f"{FIELD}: xyz", f"{where}: not numbers ({xyz.dtype})")
        valid = arrays.get("valid")
        if valid is None:
            valid = np.isfinite(xyz).all(axis=2)
        elif valid.shape != xyz.shape[:2]:
            raise SceneImportError(path, f"{FIELD}: valid", f"{where}: shape {valid.shape}; expected {xyz.shape[:2]} "
                                   f"(T, K) like xyz")
        elif valid.dtype != bool:
            if not np.issubdtype(valid.dtype, np.number) or not np.isfinite(valid).all():
                raise SceneImportError(path, f"{FIELD}: valid", f"{where}: expected bool or finite numbers")
            valid = valid > 0.5
        finite = np.isfinite(xyz).all(axis=2)
        if (valid & ~finite).any():
            t, k = map(int, np.argwhere(valid & ~finite)[0])
            raise SceneImportError(path, f"{FIELD}: xyz", f"{where}: frame {t}, keypoint {k} is valid but not finite; "
                                   f"expected finite metres wherever valid")
        lost = np.flatnonzero(~finite.any(axis=0))
        if lost.size:
            raise SceneImportError(path, f"{FIELD}: xyz", f"{where}: keypoint {int(lost[0])} has no finite value in "
                                   f"any frame")
        big = float(np.nanmax(np.abs(xyz))) if xyz.size else 0.0
        if big > MAX_ABS_M:
            raise SceneImportError(path, f"{FIELD}: xyz", f"{where}: |coordinate| up to {big:.4g}; expected metres "
                                   f"(under {MAX_ABS_M:g}); millimetres? divide by 1000")
        xyz, rule = fit_time(xyz, timing, path, f"{FIELD}: xyz")
        valid, _ = fit_time(valid, timing, path, f"{FIELD}: valid")
        held.append(int((~np.isfinite(xyz).all(axis=2)).sum()))
        xyz = _hold(xyz)
        offset = float(np.median(np.linalg.norm(xyz[0] - ref, axis=1))) if K else 0.0
        if offset > MAX_FRAME0_OFFSET_M:
            raise SceneImportError(path, f"{FIELD}: xyz", f"{where}: frame 0 is a median {offset * 100:.1f} cm from the "
                                   f"keypoints (more than {MAX_FRAME0_OFFSET_M * 100:g} cm); expected the keypoints "
                                   f"stage's keypoints, in its order, in the world frame (robot base) in metres")
        xyzs.append(xyz)
        valids.append(valid)
        rules.append(rule)
        offsets.append(round(offset, 5))
    backend = ImportedTracks3D(xyz=np.stack(xyzs), valid=np.stack(valids), query_uv=np.asarray(query_uv, np.float64))
    return backend, {"time": rules, "frame0_offset_m": offsets, "held_values": held}
