"""Conversions between SI poses (4x4, metres) and the Dobot wire convention.

Dobot poses are (x, y, z, rx, ry, rz) in mm and degrees with the Euler angles about fixed axes
X -> Y -> Z, i.e. R = Rz(rz) @ Ry(ry) @ Rx(rx). Joint angles on the wire are degrees.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Flange (Link6) -> gripper TCP of the embedded tabletop's parallel gripper: the TCP sits 0.166 m out
# along the flange z axis (the wrist box of pipeline/sim/_render.py starts 0.166 m behind the TCP).
DEFAULT_TOOL_OFFSET_M = 0.166


def dobot_pose_to_T(pose_mm_deg) -> np.ndarray:
    """(x, y, z mm, rx, ry, rz deg) -> 4x4 pose in metres."""
    p = np.asarray(pose_mm_deg, dtype=np.float64).reshape(6)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", p[3:], degrees=True).as_matrix()  # lower-case: extrinsic
    T[:3, 3] = p[:3] / 1000.0
    return T


def T_to_dobot_pose(T: np.ndarray) -> np.ndarray:
    """4x4 pose in metres -> (x, y, z mm, rx, ry, rz deg)."""
    T = np.asarray(T, dtype=np.float64)
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    return np.concatenate([T[:3, 3] * 1000.0, rpy])


def tool_transform(offset_m: float = DEFAULT_TOOL_OFFSET_M) -> np.ndarray:
    """T_flange_tcp for a tool `offset_m` out along the flange z axis."""
    T = np.eye(4)
    T[2, 3] = float(offset_m)
    return T


def pose_m_deg_to_T(values) -> np.ndarray:
    """(x, y, z m[, rx, ry, rz deg]) -> 4x4, the rotation in the wire's convention (R = Rz @ Ry @ Rx).

    The SI form of a tool or base pose as a person writes it: metres, and degrees for readability.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size not in (3, 6):
        raise ValueError(f"expected 3 or 6 numbers (x, y, z m[, rx, ry, rz deg]), got {v.size}")
    T = np.eye(4)
    if v.size == 6:
        T[:3, :3] = Rotation.from_euler("xyz", v[3:], degrees=True).as_matrix()
    T[:3, 3] = v[:3]
    return T


def T_to_pose_m_deg(T: np.ndarray) -> np.ndarray:
    """4x4 -> (x, y, z m, rx, ry, rz deg), the inverse of `pose_m_deg_to_T`."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)])
