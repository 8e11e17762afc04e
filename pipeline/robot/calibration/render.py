"""Perspective renders of a ChArUco board seen by a pinhole camera, and synthetic calibration sets.

`render_board` warps the board image (`BoardSpec.image`) through the plane-induced homography
K [r1 r2 t] of a board pose, supersampled, then blurred and noised like a real sensor; an optional
motion blur makes a bad view. `synthetic_views` builds a whole eye-to-hand or eye-in-hand set with
known truth (images, flange poses), to test and demonstrate `calibrate`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.robot.calibration.board import BoardSpec

PX_PER_SQUARE = 120
MARGIN_PX = 60


def render_board(spec: BoardSpec, K: np.ndarray, T_cam_board: np.ndarray, size: tuple[int, int], *,
                 supersample: int = 2, blur_sigma_px: float = 0.6, noise_sigma: float = 2.0,
                 motion_blur_px: int = 0, background: int = 110, seed: int = 0,
                 board_image: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 BGR image of the board at T_cam_board (4, 4) through K (3, 3); size = (W, H)."""
    W, H = size
    img = spec.image(PX_PER_SQUARE, MARGIN_PX) if board_image is None else board_image
    ppm = PX_PER_SQUARE / spec.square_m
    # board pixel (u, v) -> board point (X, Y, 1); pixel centres sit at integer coordinates
    S = np.array([[1 / ppm, 0, (0.5 - MARGIN_PX) / ppm], [0, 1 / ppm, (0.5 - MARGIN_PX) / ppm], [0, 0, 1]])
    s = int(supersample)
    K_ss = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]]) @ np.asarray(K, np.float64)
    T = np.asarray(T_cam_board, np.float64)
    Hm = K_ss @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ S
    big = cv2.warpPerspective(img, Hm, (W * s, H * s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=int(background))
    out = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32)
    if motion_blur_px > 1:
        k = np.zeros((motion_blur_px, motion_blur_px), np.float32)
        k[motion_blur_px // 2, :] = 1.0 / motion_blur_px
        rot = cv2.getRotationMatrix2D(((motion_blur_px - 1) / 2, (motion_blur_px - 1) / 2), 30.0, 1.0)
        k = cv2.warpAffine(k, rot, k.shape[::-1])
        out = cv2.filter2D(out, -1, k / k.sum())
    if blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sigma_px)
    rng = np.random.default_rng(seed)
    out = out + rng.normal(0.0, noise_sigma, out.shape)
    grey = np.clip(np.round(out), 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_base_cam of an OpenCV camera (x right, y down, z forward) at `eye` looking at `target`."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T


@dataclass(frozen=True, eq=False)
class SyntheticSet:
    """A rendered calibration set with its truth. images: (H, W, 3) BGR per view; T_base_flange (V, 4, 4);
    names; bad: names of the views made to fail; T_base_cam: truth (eye-to-hand) or None;
    T_flange_cam: truth (eye-in-hand) or None; T_flange_board / T_base_board: the board's truth."""

    mode: str
    spec: BoardSpec
    K: np.ndarray
    size: tuple[int, int]
    images: list
    names: list
    T_base_flange: np.ndarray
    bad: tuple
    T_base_cam: np.ndarray | None
    T_flange_cam: np.ndarray | None
    T_flange_board: np.ndarray | None
    T_base_board: np.ndarray | None


def _board_in_camera(rng, spec: BoardSpec, dist_range, lateral_m: float, tilt_deg: float,
                     shift_m: float = 0.0) -> np.ndarray:
    """A random T_cam_board: the board's centre in front of the camera, tilted up to `tilt_deg`."""
    w, h = spec.size_m
    axis = rng.normal(size=3)
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    R = (Rotation.from_rotvec(axis * np.deg2rad(rng.uniform(0.3, 1.0) * tilt_deg))
         * Rotation.from_euler("z", rng.uniform(-30, 30), degrees=True)).as_matrix()
    c = np.array([rng.uniform(-lateral_m, lateral_m) + shift_m, rng.uniform(-lateral_m, lateral_m) * 0.7,
                  rng.uniform(*dist_range)])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c - R @ np.array([w / 2, h / 2, 0.0])
    return T


def synthetic_views(mode: str = "eye-to-hand", n_views: int = 14, *, seed: int = 0, spec: BoardSpec | None = None,
                    size: tuple[int, int] = (1280, 960), bad: tuple[str, ...] = ("out-of-frame", "motion-blur"),
                    pose_noise_mm: float = 0.05, pose_noise_deg: float = 0.01) -> SyntheticSet:
    """Render `n_views` good views plus one per `bad` kind ("out-of-frame", "motion-blur") with known truth.

    eye-to-hand: a fixed camera at (0.85, 0.05, 0.55) m looks at the workspace; the board rides on the
    flange. eye-in-hand: the camera rides on the flange; the board lies on the table. The recorded
    flange poses carry noise like a controller's repeatability (`pose_noise_mm`, `pose_noise_deg`).
    """
    if mode not in ("eye-to-hand", "eye-in-hand"):
        raise ValueError(f"mode: expected eye-to-hand or eye-in-hand, got {mode!r}")
    spec = spec or BoardSpec()
    rng = np.random.default_rng(seed)
    W, H = size
    K = np.array([[1000.0, 0, W / 2 - 0.5 + 3.2], [0, 1000.0, H / 2 - 0.5 - 2.1], [0, 0, 1]])
    w, h = spec.size_m
    T_base_cam = T_flange_cam = T_flange_board = T_base_board = None
    if mode == "eye-to-hand":
        T_base_cam = look_at((0.85, 0.05, 0.55), (0.25, -0.05, 0.25))
        T_flange_board = np.eye(4)
        T_flange_board[:3, :3] = Rotation.from_euler("xyz", [180.0, 0.0, 8.0], degrees=True).as_matrix()
        T_flange_board[:3, 3] = T_flange_board[:3, :3] @ -np.array([w / 2, h / 2, 0.0]) + [0.01, -0.005, 0.035]
    else:
        T_flange_cam = np.eye(4)
        T_flange_cam[:3, :3] = Rotation.from_euler("xyz", [2.0, -3.0, 91.0], degrees=True).as_matrix()
        T_flange_cam[:3, 3] = [0.06, -0.015, 0.04]
        T_base_board = np.eye(4)
        T_base_board[:3, :3] = Rotation.from_euler("xyz", [180.0, 0.0, 15.0], degrees=True).as_matrix()
        T_base_board[:3, 3] = [0.30, -0.20, 0.0]
    kinds = ["good"] * n_views + list(bad)
    images, names, poses = [], [], []
    for i, kind in enumerate(kinds):
        B = _board_in_camera(rng, spec, (0.5, 0.75), 0.06, 35.0, shift_m=0.5 if kind == "out-of-frame" else 0.0)
        if mode == "eye-to-hand":
            A = T_base_cam @ B @ np.linalg.inv(T_flange_board)
        else:
            A = T_base_board @ np.linalg.inv(B) @ np.linalg.inv(T_flange_cam)
        images.append(render_board(spec, K, B, size, seed=seed * 1000 + i,
                                   motion_blur_px=41 if kind == "motion-blur" else 0))
        names.append(f"view_{i:03d}.png" if kind == "good" else f"view_{i:03d}_{kind}.png")
        noisy = A.copy()
        noisy[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.deg2rad(pose_noise_deg), 3)).as_matrix() @ A[:3, :3]
        noisy[:3, 3] += rng.normal(0, pose_noise_mm / 1000.0, 3)
        poses.append(noisy)
    bad_names = tuple(n for n, k in zip(names, kinds) if k != "good")
    return SyntheticSet(mode, spec, K, size, images, names, np.array(poses), bad_names, T_base_cam, T_flange_cam,
                        T_flange_board, T_base_board)
