"""Scene labels that never overlap: a greedy placement in screen space, and one browser's labels.

viser draws a label at a fixed pixel size wherever its 3D position projects, so labels whose anchors
project close together ("xi0", "xi*" and "iterate 10" at the end of three trajectories that end in the
same place; the indices of keypoints a few millimetres apart) cover each other. `place_labels`
projects every anchor through the browser's camera, gives each label a box of its text's size in
pixels, and places the labels in priority order at the first candidate spot (up-right of the anchor,
then on rings around it) whose box keeps `gap_px` from every box placed before; a label with no free
spot is hidden. The spot goes back to 3D at the anchor's depth. `SceneLabels` draws one browser's
labels, with a thin leader line to each label that moved off its anchor, and places them again when
that browser's camera moves.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import viser

from emboalign_viz.app.panels.layers import LEADER_RGB

# A viser label's text is about 12 px high and 5-6 px per character (measured in Chromium); the box
# is taken a little larger so that neighbours keep clear of the text's outline.
CHAR_PX = 6.5
PAD_PX = 6.0
LABEL_H_PX = 16.0
LIFT_PX = 3.0  # the first spot: this far up and right of the anchor
DEFAULT_HEIGHT_PX = 900  # the page height assumed for a view with no browser (the server's own view)
RE_PLACE_S = 0.15  # while the camera moves, labels are placed again at most this often
# Who goes first (lower first, and last to be hidden when space runs out): xi*, xi0, the optimizer's
# iterate, then the keypoint numbers.
PRIORITY = {"xi_opt": 0.0, "xi0": 1.0, "iterate": 2.0, "kp": 10.0}


@dataclass(frozen=True)
class ViewCamera:
    """A browser's camera, as far as placing labels needs it (world frame, metres, radians)."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float  # vertical field of view
    height_px: int

    @classmethod
    def of(cls, target) -> "ViewCamera":
        """The camera of a `viser.ClientHandle`, or the initial camera of a `viser.ViserServer`."""
        if isinstance(target, viser.ClientHandle):
            cam = target.camera
            return cls(np.asarray(cam.position, float), np.asarray(cam.look_at, float),
                       np.asarray(cam.up_direction, float), float(cam.fov),
                       int(cam.image_height) or DEFAULT_HEIGHT_PX)
        cam = target.initial_camera
        up = cam.up if cam.up is not None else (0.0, 0.0, 1.0)
        return cls(np.asarray(cam.position, float), np.asarray(cam.look_at, float), np.asarray(up, float),
                   float(cam.fov), DEFAULT_HEIGHT_PX)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, up, forward) unit vectors of the image plane in the world frame."""
        fwd = self.look_at - self.position
        n = np.linalg.norm(fwd)
        fwd = fwd / n if n > 0 else np.array([0.0, 0.0, -1.0])
        right = np.cross(fwd, self.up)
        if np.linalg.norm(right) < 1e-9:  # looking along `up`: any right angle will do
            right = np.cross(fwd, [1.0, 0.0, 0.0] if abs(fwd[0]) < 0.9 else [0.0, 1.0, 0.0])
        right = right / np.linalg.norm(right)
        return right, np.cross(right, fwd), fwd

    @property
    def focal_px(self) -> float:
        """Pixels per unit of (lateral offset / depth)."""
        return self.height_px / (2.0 * np.tan(self.fov / 2.0))

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixel coordinates (x right, y up, 0 at the image centre) and (N,) depths of points (N, 3)."""
        right, up, fwd = self.basis()
        d = np.asarray(xyz, float).reshape(-1, 3) - self.position
        depth = d @ fwd
        with np.errstate(divide="ignore", invalid="ignore"):
            px = self.focal_px * np.stack([d @ right, d @ up], axis=1) / depth[:, None]
        return px, depth


@dataclass(frozen=True)
class LabelRequest:
    """A label to place: its text, the 3D point it names, and its priority (lower goes first)."""

    key: str
    text: str
    anchor: tuple[float, float, float]
    priority: float = 0.0


@dataclass(frozen=True)
class PlacedLabel:
    """Where a label went: `position` is its box's bottom-left corner in 3D (viser anchor "bottom-left")."""

    key: str
    text: str
    anchor: np.ndarray  # (3,)
    position: np.ndarray  # (3,)
    box: tuple[float, float, float, float]  # (x0, y0, x1, y1) pixels, y up; all nan when hidden
    visible: bool
    moved: bool  # placed off its first spot (a leader line joins it to its anchor)
    leader_end: np.ndarray  # (3,) the box's point nearest the anchor


def label_size_px(text: str) -> tuple[float, float]:
    """(width, height) in pixels of the box a viser label of `text` takes."""
    return CHAR_PX * max(len(text), 1) + PAD_PX, LABEL_H_PX


def box_gap(a: Sequence[float], b: Sequence[float]) -> float:
    """Screen distance between boxes (x0, y0, x1, y1): > 0 apart, <= 0 touching or overlapping."""
    return max(b[0] - a[2], a[0] - b[2], b[1] - a[3], a[1] - b[3])


def candidate_offsets(w: float, h: float, rings: int, step: float) -> list[tuple[float, float]]:
    """Bottom-left corners, relative to the anchor, of the spots a w x h box may take, nearest first.

    First up and right of the anchor; then on ring r (r * step pixels out) in eight directions,
    the box on the far side of the ring from the anchor.
    """
    out = [(LIFT_PX, LIFT_PX)]
    dirs = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1))
    for r in range(1, rings + 1):
        for ux, uy in dirs:
            x = r * step * ux + (0.0 if ux > 0 else -w if ux < 0 else -w / 2)
            y = r * step * uy + (0.0 if uy > 0 else -h if uy < 0 else -h / 2)
            out.append((x, y))
    return out


def place_labels(requests: Sequence[LabelRequest], camera: ViewCamera, *, gap_px: float = 3.0,
                 rings: int = 4) -> list[PlacedLabel]:
    """Place labels so that no two boxes come closer than `gap_px` on screen; returned in request order.

    Greedy by priority: each label takes the first candidate spot (`candidate_offsets`) free of the
    boxes already placed; one that finds none, or whose anchor is behind the camera, is hidden.
    """
    order = sorted(range(len(requests)), key=lambda i: (requests[i].priority, i))
    anchors = np.array([r.anchor for r in requests], float).reshape(-1, 3)
    px, depth = camera.project(anchors)
    right, up, _ = camera.basis()
    placed: list[tuple[float, float, float, float]] = []
    out: dict[int, PlacedLabel] = {}
    nan_box = (float("nan"),) * 4
    for i in order:
        req, a = requests[i], anchors[i]
        w, h = label_size_px(req.text)
        spot = None
        if depth[i] > 1e-6 and np.isfinite(px[i]).all():
            for j, (dx, dy) in enumerate(candidate_offsets(w, h, rings, h + gap_px)):
                box = (px[i, 0] + dx, px[i, 1] + dy, px[i, 0] + dx + w, px[i, 1] + dy + h)
                if all(box_gap(box, b) >= gap_px for b in placed):
                    spot = (j, dx, dy, box)
                    break
        if spot is None:
            out[i] = PlacedLabel(req.key, req.text, a, a.copy(), nan_box, False, False, a.copy())
            continue
        j, dx, dy, box = spot
        placed.append(box)
        m = depth[i] / camera.focal_px  # metres per pixel at the anchor's depth
        near_x = float(np.clip(0.0, dx, dx + w))
        near_y = float(np.clip(0.0, dy, dy + h))
        out[i] = PlacedLabel(req.key, req.text, a, a + m * (dx * right + dy * up), tuple(map(float, box)), True,
                             j > 0, a + m * (near_x * right + near_y * up))
    return [out[i] for i in range(len(requests))]


class SceneLabels:
    """One browser's labels in its scene subtree, placed by `place_labels` through its camera.

    Owners `set` and `clear` labels, then call `place`. A browser's camera moves call `camera_moved`,
    which places them again at most every `RE_PLACE_S` seconds, and once more when the camera stops.

    Args:
        scene: the browser's scene API.
        prefix: the browser's scene subtree.
        camera: returns the browser's camera now.
    """

    def __init__(self, scene: viser.SceneApi, prefix: str, camera: Callable[[], ViewCamera]) -> None:
        self.scene = scene
        self.prefix = prefix
        self._camera = camera
        self._requests: dict[str, LabelRequest] = {}
        self.handles: dict[str, viser.LabelHandle] = {}
        self.placed: dict[str, PlacedLabel] = {}
        self.leaders = None
        self._lock = threading.RLock()
        self._timer: threading.Timer | None = None
        self._closed = False

    def set(self, key: str, text: str, anchor, priority: float = 0.0) -> None:
        """Add or change label `key` (shown once `place` runs)."""
        with self._lock:
            self._requests[key] = LabelRequest(key, str(text), tuple(float(x) for x in np.asarray(anchor)[:3]),
                                               float(priority))

    def clear(self, key: str) -> None:
        """Take label `key` away (at the next `place`)."""
        with self._lock:
            self._requests.pop(key, None)

    def clear_prefix(self, prefix: str) -> None:
        """Take away every label whose key starts with `prefix`."""
        with self._lock:
            for k in [k for k in self._requests if k.startswith(prefix)]:
                del self._requests[k]

    def place(self) -> None:
        """Place every label through the camera now and send the changes."""
        with self._lock:
            if self._closed:
                return
            reqs = list(self._requests.values())
            placed = place_labels(reqs, self._camera()) if reqs else []
            self.placed = {p.key: p for p in placed}
            for key in [k for k in self.handles if k not in self.placed]:
                self.handles.pop(key).remove()
            for p in placed:
                h = self.handles.get(p.key)
                if h is None:
                    self.handles[p.key] = self.scene.add_label(
                        f"{self.prefix}/labels/{p.key}", p.text, position=tuple(p.position), anchor="bottom-left",
                        visible=p.visible)
                else:
                    if h.text != p.text:
                        h.text = p.text
                    h.position = tuple(p.position)
                    h.visible = p.visible
            self._draw_leaders(placed)

    def _draw_leaders(self, placed: list[PlacedLabel]) -> None:
        seg = np.array([[p.anchor, p.leader_end] for p in placed if p.visible and p.moved], np.float32)
        if not len(seg):
            if self.leaders is not None:
                self.leaders.visible = False
            return
        self.leaders = self.scene.add_line_segments(f"{self.prefix}/labels/leaders", points=seg, colors=LEADER_RGB,
                                                    thickness=1.0, thickness_units="screen")

    def camera_moved(self) -> None:
        """The browser's camera moved: place the labels again shortly (once per burst of moves)."""
        with self._lock:
            if self._closed or self._timer is not None:
                return
            self._timer = threading.Timer(RE_PLACE_S, self._timer_fired)
            self._timer.daemon = True
            self._timer.start()

    def _timer_fired(self) -> None:
        with self._lock:
            self._timer = None
        try:
            self.place()
        except Exception:  # a browser that just left; its next view places again
            pass

    def close(self) -> None:
        """Stop placing: pending and later placements do nothing (nothing is sent)."""
        with self._lock:
            self._closed = True
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

    def remove(self) -> None:
        """Take every label and leader off the scene; later calls do nothing."""
        with self._lock:
            self.close()
            for h in [*self.handles.values(), self.leaders]:
                if h is not None:
                    try:
                        h.remove()
                    except Exception:
                        pass
            self.handles.clear()
