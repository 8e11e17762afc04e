"""SE(3) helpers: rotation vectors, rotation matrices, quaternions and 4x4 poses.

All quaternion-order conversion of the project lives here. Two orders cross our APIs:

- ``wxyz``: viser (scalar first),
- ``xyzw``: scipy's ``Rotation.from_quat`` / ``as_quat`` (scalar last).

Poses are (4, 4) float64 matrices named by frame (``T_world_ee`` maps end-effector coordinates into
the world). Functions accept a leading batch dimension wherever the docstring says ``(..., ...)``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _check_last(name: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape[a.ndim - len(shape):] != shape or a.ndim < len(shape):
        raise ValueError(f"Shape of {name} should be (..., {', '.join(map(str, shape))}), got {a.shape}.")
    return a


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) vectors -> (..., 3, 3) cross-product matrices."""
    v = _check_last("v", v, (3,))
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis * angle, rad) -> (..., 3, 3) rotation matrices (Rodrigues).

    Plain numpy so that it is cheap inside the optimizer's batched evaluation.
    """
    rv = _check_last("rotvec", rotvec, (3,))
    theta = np.linalg.norm(rv, axis=-1)[..., None, None]
    K = skew(rv)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    # Taylor expansions near zero keep the map smooth for finite differences.
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors, angle in [0, pi]."""
    R = _check_last("R", R, (3, 3))
    flat = R.reshape(-1, 3, 3)
    out = Rotation.from_matrix(flat).as_rotvec()
    return out.reshape(R.shape[:-2] + (3,))


def quat_wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder (..., 4) quaternions from viser's wxyz to scipy's xyzw."""
    q = _check_last("q_wxyz", q_wxyz, (4,))
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder (..., 4) quaternions from scipy's xyzw to viser's wxyz."""
    q = _check_last("q_xyzw", q_xyzw, (4,))
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions in scipy order (x, y, z, w), w >= 0."""
    R = _check_last("R", R, (3, 3))
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = np.where(q[:, 3:4] < 0.0, -q, q)
    return q.reshape(R.shape[:-2] + (4,))


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions in viser order (w, x, y, z), w >= 0."""
    return quat_xyzw_to_wxyz(matrix_to_quat_xyzw(R))


def quat_xyzw_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions in scipy order (x, y, z, w) -> (..., 3, 3); normalised first."""
    q = _check_last("q_xyzw", q_xyzw, (4,))
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def quat_wxyz_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions in viser order (w, x, y, z) -> (..., 3, 3); normalised first."""
    return quat_xyzw_to_matrix(quat_wxyz_to_xyzw(q_wxyz))


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4) pose."""
    R = _check_last("R", R, (3, 3))
    t = _check_last("t", t, (3,))
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid poses -> their inverses (R^T, -R^T t)."""
    T = _check_last("T", T, (4, 4))
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Apply (4, 4) pose T to (N, 3) points -> (N, 3)."""
    T = _check_last("T", T, (4, 4))
    P = _check_last("P", P, (3,))
    return P @ T[:3, :3].T + T[:3, 3]


def pose_to_xyz_wxyz(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) pose -> ((..., 3) position, (..., 4) quaternion in viser order wxyz)."""
    T = _check_last("T", T, (4, 4))
    return T[..., :3, 3].copy(), matrix_to_quat_wxyz(T[..., :3, :3])


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> bool:
    """True when every (..., 3, 3) matrix is orthonormal with determinant +1."""
    R = _check_last("R", R, (3, 3))
    eye = np.broadcast_to(np.eye(3), R.shape)
    ortho = np.allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=atol)
    return bool(ortho and np.allclose(np.linalg.det(R), 1.0, atol=atol))
