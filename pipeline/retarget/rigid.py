"""Motion retargeting (paper Sec. III-C): per-frame rigid fit of the object, xi0_t = T_obj_t T_grasp."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.core.geometry import make_pose, matrix_to_rotvec, rotvec_to_matrix
from pipeline.core.types import Grasp, Track3D, Trajectory

MIN_POINTS = 3
# Below this second singular value (metres) of the centred points they are collinear and the
# rotation about their line is undetermined.
DEGENERATE_SPREAD = 1e-6


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """The rigid transform T (proper rotation) minimising sum_i w_i ||T P_i - Q_i||^2.

    Args:
        P: (n, 3) source points.
        Q: (n, 3) target points, corresponding row by row.
        w: optional (n,) non-negative weights.

    Returns:
        (T (4, 4) with T @ P ~ Q, weighted RMS residual in the units of the points).
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise ValueError(f"Shapes of P and Q should both be (n, 3), got {P.shape} and {Q.shape}.")
    n = P.shape[0]
    if n < 1:
        raise ValueError("kabsch needs at least one point pair.")
    w = np.ones(n) if w is None else np.asarray(w, dtype=np.float64)
    if w.shape != (n,) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"w should be ({n},) non-negative with a positive sum, got shape {w.shape}.")
    wn = w / w.sum()
    cp, cq = wn @ P, wn @ Q
    H = (P - cp).T @ ((Q - cq) * wn[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T  # the reflection case flips the weakest axis
    t = cq - R @ cp
    resid = (P @ R.T + t) - Q
    rms = float(np.sqrt(wn @ np.sum(resid * resid, axis=1)))
    return make_pose(R, t), rms


def retarget(track3d: Track3D, object_kp: np.ndarray, grasp: Grasp, *, smooth_sigma: float = 1.5,
             residual_scale: float = 0.005) -> Trajectory:
    """xi0_t = T_world_obj[t] @ T_world_grasp, with T_world_obj[t] the rigid fit frame 0 -> frame t.

    Each frame uses the object's keypoints valid both at frame 0 and at frame t. A frame with fewer
    than 3 such points (or collinear ones) holds the previous frame's pose and records an infinite
    fit residual, so that the UI and the failure-mode analysis can flag it.

    The per-frame fits are then smoothed over time (`smooth_poses`): a few keypoints a few
    centimetres apart with millimetres of depth noise give rotations that jitter by tens of degrees
    from frame to frame, and the executed object would take that jitter with it.

    Args:
        track3d: lifted keypoints (T, K, 3) with validity (T, K).
        smooth_sigma: Gaussian window of the smoothing, frames (0 = none).
        residual_scale: metres; a frame's weight in the smoothing is exp(-(residual/scale)^2).
        object_kp: (K,) bool, the keypoints on the grasped object.
        grasp: the grasp at t = 0.

    Returns:
        Trajectory with T_world_obj[0] = I, fit_residual (T,) metres, source "retarget:<rollout>".
    """
    xyz = np.asarray(track3d.xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"Shape of track3d.xyz should be (T, K, 3), got {xyz.shape}.")
    T, K, _ = xyz.shape
    valid = np.asarray(track3d.valid, dtype=bool)
    if valid.shape != (T, K):
        raise ValueError(f"Shape of track3d.valid should be (T, K) = ({T}, {K}), got {valid.shape}.")
    obj = np.asarray(object_kp)
    if obj.shape != (K,) or obj.dtype != bool:
        raise ValueError(f"object_kp should be a ({K},) bool array, got {obj.shape} {obj.dtype}.")
    T_world_grasp = np.asarray(grasp.T_world_grasp, dtype=np.float64)
    if T_world_grasp.shape != (4, 4):
        raise ValueError(f"Shape of grasp.T_world_grasp should be (4, 4), got {T_world_grasp.shape}.")

    finite = np.isfinite(xyz).all(axis=-1)
    if track3d.fill is not None:
        # Keypoints hidden behind something still follow their object (see pipeline.selection.spatial); only
        # held and vanished ones carry no information about the object's motion.
        valid = valid | (np.asarray(track3d.fill) == 1)
    T_world_obj = np.repeat(np.eye(4)[None], T, axis=0)
    residual = np.zeros(T)
    base = obj & valid[0] & finite[0]
    for t in range(1, T):
        use = base & valid[t] & finite[t]
        P, Q = xyz[0, use], xyz[t, use]
        ok = use.sum() >= MIN_POINTS
        if ok:
            spread = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
            ok = spread[1] > DEGENERATE_SPREAD
        if ok:
            T_world_obj[t], residual[t] = kabsch(P, Q)
        else:
            T_world_obj[t] = T_world_obj[t - 1]
            residual[t] = np.inf
    if base.sum() < MIN_POINTS:
        residual[0] = np.inf
    _bridge_gaps(T_world_obj, np.isfinite(residual))
    if smooth_sigma > 0:
        T_world_obj = smooth_poses(T_world_obj, residual, smooth_sigma, residual_scale)
    return Trajectory(
        T_world_ee=T_world_obj @ T_world_grasp,
        T_world_obj=T_world_obj,
        fit_residual=residual,
        source=f"retarget:{track3d.rollout}",
    )


def describe_fit(residual: np.ndarray) -> str:
    """The retarget stage's note: the largest finite rigid-fit residual, and the frames without a fit apart.

    A frame has no fit (an infinite residual, see `retarget`) when fewer than `MIN_POINTS` of the grasped
    object's keypoints are tracked at both frame 0 and that frame, or when they are collinear; counting
    those as infinite would hide the residual of every frame that was fitted.

    Args:
        residual: (T,) metres per frame, inf where the frame has no fit.
    """
    r = np.asarray(residual, dtype=np.float64)
    finite = np.isfinite(r)
    if not finite.any():
        return (f"no frame has a rigid fit (fewer than {MIN_POINTS} non-collinear object keypoints tracked "
                f"from frame 0 on)")
    text = f"max rigid-fit residual {np.max(r[finite]) * 1000:.1f} mm over {int(finite.sum())} fitted frame(s)"
    gaps = np.flatnonzero(~finite)
    if gaps.size:
        text += (f"; {gaps.size} of {r.size} frame(s) without a fit (fewer than {MIN_POINTS} non-collinear "
                 f"object keypoints tracked there, pose interpolated): t={_runs(gaps)}")
    return text


def _runs(idx: np.ndarray) -> str:
    """Frame indices as runs, e.g. "3-5,9"."""
    out, start = [], None
    for k, t in enumerate(idx):
        if start is None:
            start = t
        if k + 1 == len(idx) or idx[k + 1] != t + 1:
            out.append(f"{start}" if start == t else f"{start}-{t}")
            start = None
    return ",".join(out)


def _bridge_gaps(T_world_obj: np.ndarray, good: np.ndarray) -> None:
    """Frames without a fit between two fitted frames get the pose interpolated between them.

    Translation linearly, rotation along the geodesic; a gap at the end keeps the last fitted pose
    (it was already held). The residual stays infinite so that the gap remains visible.
    """
    idx = np.flatnonzero(good)
    for a, b in zip(idx[:-1], idx[1:]):
        if b - a < 2:
            continue
        Ta, Tb = T_world_obj[a], T_world_obj[b]
        dr = matrix_to_rotvec(Tb[:3, :3] @ Ta[:3, :3].T)
        for t in range(a + 1, b):
            u = (t - a) / (b - a)
            T_world_obj[t] = make_pose(rotvec_to_matrix(u * dr) @ Ta[:3, :3], (1 - u) * Ta[:3, 3] + u * Tb[:3, 3])


def smooth_poses(T_world_obj: np.ndarray, residual: np.ndarray, sigma: float, scale: float) -> np.ndarray:
    """Gaussian-weighted average of nearby poses (rotations by their chordal mean), frames with a
    poor rigid fit counting less; frame 0 stays the identity."""
    T = T_world_obj.shape[0]
    r = np.where(np.isfinite(residual), residual, 10.0 * scale)
    w_fit = np.exp(-((r / scale) ** 2)) + 1e-6
    half = int(np.ceil(3 * sigma))
    rots = Rotation.from_matrix(T_world_obj[:, :3, :3])
    out = T_world_obj.copy()
    for t in range(1, T):
        lo, hi = max(t - half, 0), min(t + half + 1, T)
        w = np.exp(-0.5 * ((np.arange(lo, hi) - t) / sigma) ** 2) * w_fit[lo:hi]
        w = w / w.sum()
        out[t, :3, :3] = rots[lo:hi].mean(weights=w).as_matrix()
        out[t, :3, 3] = w @ T_world_obj[lo:hi, :3, 3]
    return out
