"""The ChArUco board: its spec ("squares_x=7,squares_y=5,square=0.03,marker=0.022,dict=DICT_5X5_100"),
its OpenCV object, and the board's pose in one image (`detect_view`).

OpenCV's board frame: origin at the board's outer corner next to square (0, 0), x along the
`squares_x` side, y along the `squares_y` side, z = x cross y (into the board when it faces the camera).
Lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SPEC_KEYS = ("squares_x", "squares_y", "square", "marker", "dict", "legacy")


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares per side, square and marker side (m), the ArUco dictionary's name, and
    whether it uses OpenCV's pre-4.6 layout (`legacy`, for boards printed with older OpenCV)."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.03
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    @property
    def spec(self) -> str:
        """The spec string that `parse_board_spec` reads back."""
        return (f"squares_x={self.squares_x},squares_y={self.squares_y},square={self.square_m:g},"
                f"marker={self.marker_m:g},dict={self.dictionary}" + (",legacy=1" if self.legacy else ""))

    @property
    def size_m(self) -> tuple[float, float]:
        """Board width (x) and height (y) in metres."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)
        b.setLegacyPattern(self.legacy)
        return b

    def image(self, px_per_square: int = 120, margin_px: int = 60) -> np.ndarray:
        """The board drawn (uint8 grey, white margin): pixel (margin + X * px_per_m - 0.5) is board x = X."""
        size = (self.squares_x * px_per_square + 2 * margin_px, self.squares_y * px_per_square + 2 * margin_px)
        return self.board().generateImage(size, marginSize=margin_px, borderBits=1)


def parse_board_spec(text: str, where: str = "--board") -> BoardSpec:
    """A BoardSpec from "key=value,..." (keys squares_x, squares_y, square, marker [m], dict, legacy)."""
    values: dict[str, str] = {}
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        key, sep, value = part.partition("=")
        key = key.strip().lower()
        if not sep or key not in SPEC_KEYS:
            raise ValueError(f"{where}: {key or part}: expected key=value with key one of {', '.join(SPEC_KEYS)} "
                             "(e.g. squares_x=7,squares_y=5,square=0.03,marker=0.022,dict=DICT_5X5_100)")
        values[key] = value.strip()
    missing = [k for k in ("squares_x", "squares_y", "square", "marker") if k not in values]
    if missing:
        raise ValueError(f"{where}: {missing[0]}: missing; the spec needs squares_x, squares_y, square, marker")
    try:
        sx, sy = int(values["squares_x"]), int(values["squares_y"])
    except ValueError:
        raise ValueError(f"{where}: squares_x/squares_y: expected integers, got {values['squares_x']!r}, "
                         f"{values['squares_y']!r}") from None
    try:
        square, marker = float(values["square"]), float(values["marker"])
    except ValueError:
        raise ValueError(f"{where}: square/marker: expected lengths in metres, got {values['square']!r}, "
                         f"{values['marker']!r}") from None
    if sx < 2 or sy < 2:
        raise ValueError(f"{where}: squares_x/squares_y: expected at least 2 squares per side, got {sx}x{sy}")
    if not (0 < marker < square <= 0.5):
        raise ValueError(f"{where}: square/marker: expected 0 < marker < square <= 0.5 m (metres, not mm), "
                         f"got square={square:g}, marker={marker:g}")
    name = values.get("dict", "DICT_5X5_100").upper()
    if not name.startswith("DICT_") or not isinstance(getattr(cv2.aruco, name, None), int):
        raise ValueError(f"{where}: dict: expected an OpenCV ArUco dictionary such as DICT_5X5_100, got {name!r}")
    legacy = values.get("legacy", "0").lower() in ("1", "true", "yes")
    spec = BoardSpec(sx, sy, square, marker, name, legacy)
    n_markers = (sx * sy) // 2
    size = int(name.rsplit("_", 1)[-1]) if name.rsplit("_", 1)[-1].isdigit() else 10**6
    if n_markers > size:
        raise ValueError(f"{where}: dict: a {sx}x{sy} board needs {n_markers} markers; {name} has {size}")
    return spec


@dataclass(frozen=True, eq=False)
class ViewDetection:
    """The board in one image. ok: usable; reason: why not ("" when ok); n_corners: ChArUco corners
    found; obj_points (N, 3) m board frame, img_points (N, 2) px; T_cam_board (4, 4) from PnP;
    reproj_px: RMS reprojection error of that pose (px)."""

    name: str
    ok: bool
    reason: str
    n_corners: int = 0
    obj_points: np.ndarray | None = None
    img_points: np.ndarray | None = None
    T_cam_board: np.ndarray | None = None
    reproj_px: float = float("nan")


def pose_to_T(rvec, tvec) -> np.ndarray:
    """4x4 from an OpenCV rotation vector and translation."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def reprojection_rms(obj: np.ndarray, img: np.ndarray, T_cam_board: np.ndarray, K, dist) -> tuple[float, np.ndarray]:
    """RMS and per-point reprojection error (px) of board points at a pose."""
    rvec = cv2.Rodrigues(T_cam_board[:3, :3])[0]
    proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, T_cam_board[:3, 3], K, dist)
    err = np.linalg.norm(proj.reshape(-1, 2) - img.reshape(-1, 2), axis=1)
    return float(np.sqrt(np.mean(err**2))), err


def detect_view(image: np.ndarray, spec: BoardSpec, K: np.ndarray, dist: np.ndarray | None = None, *,
                name: str = "", min_corners: int = 6, max_reproj_px: float = 1.0,
                board: cv2.aruco.CharucoBoard | None = None) -> ViewDetection:
    """Find the board, check it, and solve its pose; a view that cannot be used says why."""
    board = board or spec.board()
    dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, marker_corners, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    n = 0 if ids is None else len(ids)
    if n == 0:
        found = 0 if marker_corners is None else len(marker_corners)
        return ViewDetection(name, False, f"board not found ({found} markers, no ChArUco corner)")
    if n < min_corners:
        return ViewDetection(name, False, f"too few corners: {n} (need {min_corners})", n)
    if board.checkCharucoCornersCollinear(ids):
        return ViewDetection(name, False, f"the {n} corners found are collinear", n)
    obj, img = board.matchImagePoints(corners, ids)
    obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return ViewDetection(name, False, "PnP failed on the corners found", n)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    T = pose_to_T(rvec, tvec)
    rms, _ = reprojection_rms(obj, img, T, K, dist)
    if T[2, 3] <= 0:
        return ViewDetection(name, False, "the board pose is behind the camera", n, obj, img, T, rms)
    if rms > max_reproj_px:
        return ViewDetection(name, False, f"reprojection error {rms:.2f} px over the {max_reproj_px:g} px threshold",
                             n, obj, img, T, rms)
    return ViewDetection(name, True, "", n, obj, img, T, rms)
