"""`calibrate`: hand-eye calibration of a camera against the Nova 2 from a folder of board images and
their flange poses, with every unusable or inconsistent view named and dropped; `write_result` saves
T_base_cam.txt (what `emboalign-viz import --extrinsics` reads) and a report.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.robot.calibration.board import BoardSpec, detect_view
from pipeline.robot.calibration.handeye import MODES, HandEyeSolution, solve
from pipeline.robot.calibration.poses import PoseEntry


@dataclass(frozen=True)
class CalibrationConfig:
    """Thresholds of `calibrate`: a view is dropped with fewer than `min_corners` ChArUco corners, a PnP
    reprojection error over `max_reproj_px`, or (after the solve) a residual over `max_residual_mm` or
    `max_residual_deg` against the others. `method`: OpenCV's closed form (tsai, park, horaud, andreff,
    daniilidis); `refine`: then minimise every corner's reprojection error over X and Y jointly."""

    min_corners: int = 6
    max_reproj_px: float = 1.0
    max_residual_mm: float = 5.0
    max_residual_deg: float = 0.5
    method: str = "park"
    refine: bool = True


@dataclass(frozen=True)
class ViewReport:
    """One view: kept or why dropped; corners; PnP reprojection (px); joint-solution reprojection (px)
    and residual (mm, deg) of the AX = XB consistency (NaN for a view dropped before the solve)."""

    image: str
    kept: bool
    reason: str
    n_corners: int
    pnp_reproj_px: float
    reproj_px: float = float("nan")
    residual_mm: float = float("nan")
    residual_deg: float = float("nan")


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """mode; X: T_base_cam (eye-to-hand) or T_flange_cam (eye-in-hand); Y: T_flange_board (eye-to-hand)
    or T_base_board (eye-in-hand); views: every view's report; solution: the kept views' solve."""

    mode: str
    spec: BoardSpec
    X: np.ndarray
    Y: np.ndarray
    views: tuple[ViewReport, ...]
    solution: HandEyeSolution

    @property
    def kept(self) -> tuple[ViewReport, ...]:
        """The views the answer rests on."""
        return tuple(v for v in self.views if v.kept)

    @property
    def dropped(self) -> tuple[ViewReport, ...]:
        """The views left out, each with its reason."""
        return tuple(v for v in self.views if not v.kept)

    def T_base_cam(self, T_base_flange: np.ndarray | None = None) -> np.ndarray:
        """The camera in the robot base: X (eye-to-hand), or T_base_flange @ X at a flange pose (eye-in-hand)."""
        if self.mode == "eye-to-hand":
            return self.X.copy()
        if T_base_flange is None:
            raise ValueError("eye-in-hand: the camera moves with the flange; give the flange pose of the scene's image")
        return np.asarray(T_base_flange, np.float64) @ self.X

    def summary(self) -> dict:
        """The result as JSON-able numbers (mm, deg, px)."""
        kept = self.kept
        sol = self.solution
        return {"mode": self.mode, "board": self.spec.spec, "kept": len(kept), "dropped": len(self.dropped),
                "X_name": "T_base_cam" if self.mode == "eye-to-hand" else "T_flange_cam",
                "X": self.X.tolist(),
                "Y_name": "T_flange_board" if self.mode == "eye-to-hand" else "T_base_board", "Y": self.Y.tolist(),
                "reproj_rms_px": float(np.sqrt(np.mean(sol.reproj_px**2))),
                "residual_mm": {"mean": float(sol.residual_mm.mean()), "max": float(sol.residual_mm.max())},
                "residual_deg": {"mean": float(sol.residual_deg.mean()), "max": float(sol.residual_deg.max())},
                "views": [v.__dict__ for v in self.views]}


def _read_image(folder: Path, name: str) -> np.ndarray | None:
    path = folder / name
    return cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None


def calibrate(images_dir: str | Path, entries: list[PoseEntry], spec: BoardSpec, K: np.ndarray,
              dist: np.ndarray | None = None, mode: str = "eye-to-hand", config: CalibrationConfig = CalibrationConfig(),
              progress: Callable[[float, str], None] | None = None) -> CalibrationResult:
    """Hand-eye calibration from the images in `images_dir` named by `entries` (with their flange poses).

    Raises ValueError when fewer than 3 views survive, naming every dropped view and why.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
    folder, board = Path(images_dir), spec.board()
    K = np.asarray(K, np.float64)
    reports: dict[int, ViewReport] = {}
    dets = {}
    for i, e in enumerate(entries):
        if progress:
            progress(i / max(len(entries), 1) * 0.8, f"detecting the board in {e.image}")
        img = _read_image(folder, e.image)
        if img is None:
            reports[i] = ViewReport(e.image, False, f"image not found or unreadable in {folder}", 0, float("nan"))
            continue
        d = detect_view(img, spec, K, dist, name=e.image, min_corners=config.min_corners,
                        max_reproj_px=config.max_reproj_px, board=board)
        reports[i] = ViewReport(e.image, d.ok, d.reason, d.n_corners, d.reproj_px)
        if d.ok:
            dets[i] = d
    keep = sorted(dets)
    sol = None
    while True:
        if len(keep) < 3:
            why = "; ".join(f"{r.image}: {r.reason}" for r in reports.values() if not r.kept) or "none dropped"
            raise ValueError(f"calibrate: only {len(keep)} usable views of {len(entries)}; need at least 3 with "
                             f"different orientations (dropped: {why})")
        if progress:
            progress(0.85, f"solving hand-eye from {len(keep)} views")
        sol = solve(mode, np.array([entries[i].T_base_flange for i in keep]),
                    np.array([dets[i].T_cam_board for i in keep]), [dets[i].obj_points for i in keep],
                    [dets[i].img_points for i in keep], K, dist, method=config.method, refine=config.refine)
        over = np.maximum(sol.residual_mm / config.max_residual_mm, sol.residual_deg / config.max_residual_deg)
        worst = int(np.argmax(over))
        if over[worst] <= 1.0:
            break
        i = keep.pop(worst)
        r = reports[i]
        reports[i] = ViewReport(r.image, False, f"inconsistent with the other views: residual "
                                f"{sol.residual_mm[worst]:.2f} mm, {sol.residual_deg[worst]:.3f} deg (thresholds "
                                f"{config.max_residual_mm:g} mm, {config.max_residual_deg:g} deg): a wrong pose or "
                                "a board that moved", r.n_corners, r.pnp_reproj_px,
                                float(sol.reproj_px[worst]), float(sol.residual_mm[worst]), float(sol.residual_deg[worst]))
    for k, i in enumerate(keep):
        r = reports[i]
        reports[i] = ViewReport(r.image, True, "", r.n_corners, r.pnp_reproj_px, float(sol.reproj_px[k]),
                                float(sol.residual_mm[k]), float(sol.residual_deg[k]))
    if progress:
        progress(1.0, f"done: {len(keep)} views kept, {len(entries) - len(keep)} dropped")
    return CalibrationResult(mode, spec, sol.X, sol.Y, tuple(reports[i] for i in range(len(entries))), sol)


def _matrix_text(T: np.ndarray, comment: list[str]) -> str:
    lines = [f"# {c}" for c in comment]
    lines += [" ".join(f"{v: .9f}" for v in row) for row in np.asarray(T)]
    return "\n".join(lines) + "\n"


def write_result(result: CalibrationResult, out_dir: str | Path, T_base_flange_scene: np.ndarray | None = None) -> dict:
    """Write the calibration to `out_dir`; returns {what: path}.

    eye-to-hand: T_base_cam.txt. eye-in-hand: T_flange_cam.txt, and T_base_cam.txt when the flange pose
    of the scene's image is given. Always calibration.json (the summary, every view's errors) and
    T_flange_board.txt / T_base_board.txt (the board's pose, the other unknown).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}
    s = result.summary()
    stats = (f"{len(result.kept)} views kept, {len(result.dropped)} dropped; reprojection RMS "
             f"{s['reproj_rms_px']:.3f} px; AX=XB residual max {s['residual_mm']['max']:.2f} mm, "
             f"{s['residual_deg']['max']:.3f} deg")
    if result.mode == "eye-to-hand" or T_base_flange_scene is not None:
        p = out / "T_base_cam.txt"
        title = (f"T_base_cam: camera -> robot base (4x4, metres), from emboalign-viz calibrate ({result.mode}); "
                 "for emboalign-viz import --extrinsics")
        p.write_text(_matrix_text(result.T_base_cam(T_base_flange_scene), [title, stats]))
        written["T_base_cam"] = str(p)
    if result.mode == "eye-in-hand":
        p = out / "T_flange_cam.txt"
        p.write_text(_matrix_text(result.X, ["T_flange_cam: camera -> flange (4x4, metres), eye-in-hand", stats]))
        written["T_flange_cam"] = str(p)
    name = s["Y_name"]
    p = out / f"{name}.txt"
    p.write_text(_matrix_text(result.Y, [f"{name}: the board's pose (4x4, metres)"]))
    written[name] = str(p)
    p = out / "calibration.json"
    p.write_text(json.dumps(s | {"files": written}, indent=1, default=float))
    written["report"] = str(p)
    return written
