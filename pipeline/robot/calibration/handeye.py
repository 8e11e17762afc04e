"""Hand-eye calibration from flange poses and board poses: OpenCV's closed form, then a joint
refinement on the reprojection error of every corner, and the AX = XB consistency of each view.

Notation: A_i = T_base_flange_i (the robot, per view), B_i = T_cam_board_i (PnP, per view).
- eye-to-hand (camera fixed, board on the flange): X = T_base_cam, Y = T_flange_board,
  A_i @ Y = X @ B_i, so the board predicted in the camera is inv(X) @ A_i @ Y.
- eye-in-hand (camera on the flange, board fixed): X = T_flange_cam, Y = T_base_board,
  A_i @ X @ B_i = Y, so the board predicted in the camera is inv(X) @ inv(A_i) @ Y.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

MODES = ("eye-to-hand", "eye-in-hand")
ROBUST_PX = 2.0  # corner residuals beyond this many pixels count linearly in the refinement
METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
           "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}


@dataclass(frozen=True, eq=False)
class HandEyeSolution:
    """X (4, 4) and Y (4, 4) as in the module docstring; per view (V,): reproj_px (RMS of the joint
    solution), residual_mm / residual_deg (predicted vs PnP board pose: the AX = XB consistency);
    closed_form_X: OpenCV's `calibrateHandEye` answer before refinement; refined: whether it ran."""

    mode: str
    X: np.ndarray
    Y: np.ndarray
    reproj_px: np.ndarray
    residual_mm: np.ndarray
    residual_deg: np.ndarray
    closed_form_X: np.ndarray
    refined: bool


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _to_params(T: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def _from_params(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[:3]).as_matrix()
    T[:3, 3] = p[3:6]
    return T


def predicted_board(mode: str, X: np.ndarray, Y: np.ndarray, A: np.ndarray) -> np.ndarray:
    """T_cam_board the solution predicts for one flange pose A."""
    return _inv(X) @ (A if mode == "eye-to-hand" else _inv(A)) @ Y


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_matrix(np.array([t[:3, :3] for t in Ts])).mean().as_matrix()
    T[:3, 3] = np.mean([t[:3, 3] for t in Ts], axis=0)
    return T


def closed_form(mode: str, A: np.ndarray, B: np.ndarray, method: str = "park") -> tuple[np.ndarray, np.ndarray]:
    """X from `cv2.calibrateHandEye`, and Y as the mean of its per-view estimates."""
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    # eye-in-hand: gripper->base is A itself; eye-to-hand: pass base->gripper and OpenCV returns cam->base
    G = [a if mode == "eye-in-hand" else _inv(a) for a in A]
    R, t = cv2.calibrateHandEye([g[:3, :3] for g in G], [g[:3, 3] for g in G], [b[:3, :3] for b in B],
                                [b[:3, 3] for b in B], method=METHODS[method])
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, np.asarray(t).reshape(3)
    if mode == "eye-to-hand":
        Y = _mean_pose([_inv(a) @ X @ b for a, b in zip(A, B)])
    else:
        Y = _mean_pose([a @ X @ b for a, b in zip(A, B)])
    return X, Y


def _project(obj: np.ndarray, T: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    return cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, T[:3, 3], K, dist)[0].reshape(-1, 2)


def _pose_diff(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    d = _inv(T_a) @ T_b
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1000.0), float(np.rad2deg(
        np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec())))


def solve(mode: str, A: np.ndarray, B: np.ndarray, obj: list[np.ndarray], img: list[np.ndarray], K: np.ndarray,
          dist: np.ndarray | None = None, *, method: str = "park", refine: bool = True) -> HandEyeSolution:
    """Solve X and Y from V >= 3 views: A (V, 4, 4) flange poses, B (V, 4, 4) board poses from PnP,
    and each view's board points obj (N_i, 3) m with their detections img (N_i, 2) px."""
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    if A.ndim != 3 or A.shape[1:] != (4, 4) or A.shape != B.shape:
        raise ValueError(f"A and B should both have shape (V, 4, 4), got {A.shape} and {B.shape}.")
    if len(A) < 3:
        raise ValueError(f"hand-eye needs at least 3 usable views with different orientations, got {len(A)}")
    dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    X0, Y0 = closed_form(mode, A, B, method)
    X, Y = X0, Y0
    if refine:
        def residuals(p: np.ndarray) -> np.ndarray:
            Xp, Yp = _from_params(p[:6]), _from_params(p[6:])
            return np.concatenate([(_project(o, predicted_board(mode, Xp, Yp, a), K, dist) - i).ravel()
                                   for a, o, i in zip(A, obj, img)])

        # soft_l1: a view with a wrong pose costs linearly beyond a few pixels, so it cannot drag the
        # answer while it is still in; `calibrate` then names and drops it by its residual
        fit = least_squares(residuals, np.concatenate([_to_params(X0), _to_params(Y0)]), method="trf",
                            loss="soft_l1", f_scale=ROBUST_PX, x_scale="jac", max_nfev=2000)
        X, Y = _from_params(fit.x[:6]), _from_params(fit.x[6:])
    reproj, res_mm, res_deg = [], [], []
    for a, b, o, i in zip(A, B, obj, img):
        P = predicted_board(mode, X, Y, a)
        err = np.linalg.norm(_project(o, P, K, dist) - i, axis=1)
        reproj.append(float(np.sqrt(np.mean(err**2))))
        mm, deg = _pose_diff(P, b)
        res_mm.append(mm)
        res_deg.append(deg)
    return HandEyeSolution(mode, X, Y, np.array(reproj), np.array(res_mm), np.array(res_deg), X0, refine)


def robot_world_hand_eye(mode: str, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """X and Y at once from `cv2.calibrateRobotWorldHandEye` (Shah), a cross-check of `closed_form`."""
    # OpenCV solves (world->cam) @ (base->world) = (gripper->cam) @ (base->gripper) for (base->world, gripper->cam)
    if mode == "eye-in-hand":  # world = the board, gripper = the flange
        W2C, B2G = list(B), [_inv(a) for a in A]
    else:  # roles swapped: world = the camera seen from the board, gripper = the flange
        W2C, B2G = [_inv(b) for b in B], [_inv(a) for a in A]
    R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
        [t[:3, :3] for t in W2C], [t[:3, 3:4] for t in W2C], [t[:3, :3] for t in B2G], [t[:3, 3:4] for t in B2G],
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    T_bw, T_gc = np.eye(4), np.eye(4)
    T_bw[:3, :3], T_bw[:3, 3] = R_bw, np.asarray(t_bw).reshape(3)
    T_gc[:3, :3], T_gc[:3, 3] = R_gc, np.asarray(t_gc).reshape(3)
    if mode == "eye-in-hand":  # T_bw = T_board_base, T_gc = T_cam_flange
        return _inv(T_gc), _inv(T_bw)
    # eye-to-hand: T_board_cam @ T_cam_base = T_board_flange @ T_flange_base -> T_bw = T_cam_base, T_gc = T_board_flange
    return _inv(T_bw), _inv(T_gc)
