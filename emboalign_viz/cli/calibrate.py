"""`emboalign-viz calibrate`: camera-to-robot (hand-eye) calibration from ChArUco images and flange poses.

`calibrate_folder` is what the command calls and what tests call directly: it reads the poses file
(`pipeline.robot.calibration.poses`), the intrinsics (as `import --intrinsics` reads them), detects the
board in every image, drops and names the bad views, solves, prints the per-view errors, and writes
T_base_cam.txt (for `emboalign-viz import --extrinsics`) with calibration.json next to it.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from emboalign_viz.cli.common import UsageError, print_json
from pipeline.observation.files import read_intrinsics
from pipeline.robot.calibration import (
    POSES_FILE,
    CalibrationConfig,
    calibrate,
    parse_board_spec,
    read_poses,
    write_result,
)
from pipeline.robot.frames import dobot_pose_to_T


def _numbers(text: str, flag: str, sizes: tuple[int, ...]) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.replace(",", " ").split()])
    except ValueError:
        raise UsageError(f"{flag}: expected numbers separated by commas, got {text!r}") from None
    if v.size not in sizes or not np.all(np.isfinite(v)):
        raise UsageError(f"{flag}: expected {' or '.join(map(str, sizes))} finite numbers, got {v.size}")
    return v


def _image_size(folder: Path, names: list[str]) -> tuple[int, int]:
    for n in names:
        img = cv2.imread(str(folder / n), cv2.IMREAD_UNCHANGED)
        if img is not None:
            return img.shape[1], img.shape[0]
    raise UsageError(f"{folder}: none of the {len(names)} images named in the poses file can be read")


def calibrate_folder(images: Path, board: str, intrinsics: Path, *, poses: Path | None = None,
                     mode: str = "eye-to-hand", out_dir: Path | None = None, dist: str | None = None,
                     scene_pose: str | None = None, config: CalibrationConfig | None = None,
                     out: Callable[[str], None] = print) -> dict[str, Any]:
    """Calibrate from a folder; returns the summary (mm, deg, px) with the files written.

    Args:
        images: the folder of board images; poses: its poses file (default images/poses.json).
        board: the board spec, e.g. "squares_x=7,squares_y=5,square=0.03,marker=0.022,dict=DICT_5X5_100".
        intrinsics: K as text or JSON (the `import --intrinsics` formats), for the images' size.
        mode: "eye-to-hand" (camera fixed, board on the flange) or "eye-in-hand" (camera on the flange).
        out_dir: where the result goes (default images/calibration).
        dist: distortion coefficients "k1,k2,p1,p2[,k3]" (default none: rectified images).
        scene_pose: eye-in-hand only: the flange pose (x,y,z mm, rx,ry,rz deg) at which the scene's image
            was taken, to also write that image's T_base_cam.txt.
    """
    config = config or CalibrationConfig()
    images = Path(images)
    if not images.is_dir():
        raise UsageError(f"{images}: no such images folder")
    poses = Path(poses) if poses is not None else images / POSES_FILE
    spec = parse_board_spec(board)
    entries, frame = read_poses(poses)
    W, H = _image_size(images, [e.image for e in entries])
    K = read_intrinsics(intrinsics, W, H)
    d = None if dist is None else _numbers(dist, "--dist", (4, 5, 8))
    T_scene = None
    if scene_pose is not None:
        if mode != "eye-in-hand":
            raise UsageError("--scene-pose: only for --mode eye-in-hand (an eye-to-hand camera does not move)")
        T_scene = dobot_pose_to_T(_numbers(scene_pose, "--scene-pose", (6,)))
    out(f"calibrate ({mode}): {len(entries)} views in {images}, board {spec.spec}, poses of the {frame}")
    result = calibrate(images, entries, spec, K, d, mode, config)
    out(f"{'view':<28} {'kept':<5} {'corners':>7} {'pnp px':>7} {'px':>7} {'res mm':>7} {'res deg':>8}  reason")
    for v in result.views:
        out(f"{v.image:<28} {'yes' if v.kept else 'NO':<5} {v.n_corners:>7d} {v.pnp_reproj_px:>7.3f} "
            f"{v.reproj_px:>7.3f} {v.residual_mm:>7.2f} {v.residual_deg:>8.3f}  {v.reason}")
    written = write_result(result, out_dir if out_dir is not None else images / "calibration", T_scene)
    s = result.summary()
    out(f"kept {s['kept']}, dropped {s['dropped']}; reprojection RMS {s['reproj_rms_px']:.3f} px; AX=XB residual "
        f"mean {s['residual_mm']['mean']:.2f} mm / {s['residual_deg']['mean']:.3f} deg, "
        f"max {s['residual_mm']['max']:.2f} mm / {s['residual_deg']['max']:.3f} deg")
    for what, path in written.items():
        out(f"wrote {what}: {path}")
    if mode == "eye-in-hand" and "T_base_cam" not in written:
        out("eye-in-hand: T_base_cam of a scene image = T_base_flange (at that image) @ T_flange_cam; "
            "give --scene-pose to write it")
    return s | {"files": written}


def cmd_calibrate(args) -> int:
    """`emboalign-viz calibrate`: exit 0 when a calibration was written, 2 on bad input."""
    if args.board_image is not None:
        spec = parse_board_spec(args.board)
        px = max(40, round(args.board_dpi / 25.4 * spec.square_m * 1000))
        cv2.imwrite(str(args.board_image), spec.image(px, px // 2))
        sys.stdout.write(f"wrote {args.board_image}: {spec.spec}, {px} px per {spec.square_m * 1000:g} mm square "
                         f"(print at {args.board_dpi} dpi, then measure a square)\n")
        if args.images is None:
            return 0
    if args.images is None or args.intrinsics is None:
        raise UsageError("--images and --intrinsics are required (or only --board-image to draw the board)")
    d = CalibrationConfig()
    pick = lambda v, default: default if v is None else v
    config = CalibrationConfig(min_corners=pick(args.min_corners, d.min_corners),
                               max_reproj_px=pick(args.max_reproj_px, d.max_reproj_px),
                               max_residual_mm=pick(args.max_residual_mm, d.max_residual_mm),
                               max_residual_deg=pick(args.max_residual_deg, d.max_residual_deg),
                               method=args.method, refine=not args.no_refine)
    result = calibrate_folder(args.images, args.board, args.intrinsics, poses=args.poses, mode=args.mode,
                              out_dir=args.out, dist=args.dist, scene_pose=args.scene_pose, config=config,
                              out=lambda line: sys.stdout.write(line + "\n"))
    if args.json:
        print_json(result)
    return 0
