"""The layers of the 3D view: what each one is, its colour, its toggle, and the legend that names them.

A layer is one kind of thing drawn in the scene (the selected rollout's keypoint tracks, xi0, xi*, the
optimizer's iterate, ...). `LAYERS` says which are on by default: the selected rollout, xi0 and xi*,
so that a finished run reads at a glance; the rest are shown on request. `violation_marks` says
where the selected rollout breaks which constraint, in the constraint's colour (`constraint_rgb`, the
same colours as the optimizer's cost plot and the legend). `LayersPanel` is one browser's "Layers"
folder: a checkbox per layer and the legend.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import viser

from pipeline.core.types import RolloutCost
from pipeline.selection.eq5 import format_runs

TRACKS_RGB = (0, 200, 255)
XI0_RGB = (40, 120, 255)  # the constraints panel plots xi0 in the same blue (#2878ff)
XI_OPT_RGB = (255, 140, 0)  # and xi* in the same orange (#ff8c00)
ITERATE_RGB = (220, 0, 220)
OTHERS_RGB = (150, 150, 150)
KEYPOINTS_RGB = (255, 40, 200)
LEADER_RGB = (90, 90, 90)
# One colour per constraint, by its order in the program; no cyan, blue, orange, magenta or grey,
# which the layers above use.
CONSTRAINT_PALETTE = ("#d62728", "#2ca02c", "#9467bd", "#8c564b", "#bcbd22", "#222222", "#e6ab02", "#66c2a5",
                      "#fb9a99", "#6a3d9a")


@dataclass(frozen=True)
class Layer:
    """One toggleable layer of the 3D view."""

    key: str
    label: str  # the checkbox's label
    default: bool
    shared: bool = False  # one node for every browser: toggling it toggles it for all of them


LAYERS: tuple[Layer, ...] = (
    Layer("tracks", "Tracks (selected rollout)", True),
    Layer("marks", "Violation marks", True),
    Layer("xi0", "xi0", True),
    Layer("xi_opt", "xi*", True),
    Layer("iterates", "Optimizer iterate", False),
    Layer("others", "Other rollouts' tracks", False),
    Layer("cloud", "Point cloud (all browsers)", True, shared=True),
    Layer("kp_labels", "Keypoint labels", True),
)
LAYER_KEYS = tuple(layer.key for layer in LAYERS)


def rgb_hex(rgb: Sequence[int]) -> str:
    """(r, g, b) -> "#rrggbb"."""
    return "#" + "".join(f"{int(c):02x}" for c in rgb)


def constraint_hex(c: int) -> str:
    """The colour of the c-th constraint of the program ("#rrggbb"), the palette repeating after 10."""
    return CONSTRAINT_PALETTE[c % len(CONSTRAINT_PALETTE)]


def constraint_rgb(c: int) -> tuple[int, int, int]:
    """The colour of the c-th constraint of the program, as (r, g, b)."""
    h = constraint_hex(c)
    return int(h[1:3], 16), int(h[3:5], 16), int(h[5:7], 16)


@dataclass(frozen=True)
class ViolationMark:
    """One constraint violated at one timestep of a rollout, and the colour it is marked in."""

    t: int
    constraint: int  # index in the program's order
    name: str
    rgb: tuple[int, int, int]


def violation_marks(cost: RolloutCost | None, names: Sequence[str],
                    mask: np.ndarray | None = None) -> tuple[ViolationMark, ...]:
    """Every (timestep, constraint) at which `cost`'s rollout violates a constraint, sorted by t then constraint.

    Violated at t: `cost.values[t, c] > 0` with t in the constraint's scope (`mask[t, c]`, the
    trial's `scope_mask`; column c is `names[c]`). A NaN value is an evaluation error, shown with
    the constraint's error and not marked. Without a mask of the values' shape (T, len(names)),
    the marks are the timesteps of `cost.violations`, matched to `names` by name (a constraint that
    is not in `names`, from another program version, is left out).
    """
    if cost is None:
        return ()
    values = np.asarray(cost.values, dtype=np.float64)
    if mask is not None and values.ndim == 2 and np.shape(mask) == values.shape == (values.shape[0], len(names)):
        with np.errstate(invalid="ignore"):
            tt, cc = np.nonzero((values > 0) & np.asarray(mask, dtype=bool))
        pairs = zip(tt.tolist(), cc.tolist())
    else:
        index = {n: c for c, n in enumerate(names)}
        pairs = [(int(t), index[v.constraint]) for v in cost.violations if v.constraint in index
                 for t in v.timesteps]
    marks = {(t, c): ViolationMark(t, c, names[c], constraint_rgb(c)) for t, c in pairs}
    return tuple(marks[k] for k in sorted(marks))


def mark_points(marks: Sequence[ViolationMark], path: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Where to draw `marks` on `path` ((T, 3) metres): (M, 3) float32 points and (M, 3) uint8 colours.

    The first constraint violated at t sits on the path at t; each further one at t is stacked
    `spacing` metres above the one before, so that none hides another. Marks at a timestep where the
    path is not finite are left out.
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3:
        raise ValueError(f"Shape of path should be (T, 3), got {path.shape}.")
    pts, cols = [], []
    level: dict[int, int] = {}
    for m in marks:
        if not (0 <= m.t < len(path)) or not np.isfinite(path[m.t]).all():
            continue
        j = level.get(m.t, 0)
        level[m.t] = j + 1
        pts.append(path[m.t] + np.array([0.0, 0.0, j * spacing]))
        cols.append(m.rgb)
    return np.asarray(pts, np.float32).reshape(-1, 3), np.asarray(cols, np.uint8).reshape(-1, 3)


def _swatch(color: str, glyph: str = "━━") -> str:
    return f'<span style="color:{color}">{glyph}</span>'


def legend_markdown(constraint_names: Sequence[str], marks: Sequence[ViolationMark], rollout: int | None,
                    shown: dict[str, bool], *, lifted: bool = True, scored: bool = True) -> str:
    """The legend: each layer's colour and name (a layer that is off says so), then each constraint's colour
    with the timesteps at which the selected rollout violates it.

    Args:
        constraint_names: the program's constraints, in order (their colours are `constraint_hex(c)`).
        marks: the selected rollout's `violation_marks`.
        rollout: the selected rollout (None: none).
        shown: each layer's state in this browser (a missing key counts as on).
        lifted: whether the selected rollout has 3D tracks.
        scored: whether selection scored it (else no constraint is said to be "not violated").
    """
    def off(key: str) -> str:
        return "" if shown.get(key, True) else " _(off)_"

    who = f"rollout {rollout}" if rollout is not None else "the selected rollout"
    tracks = (f"{who}'s keypoints (thick: the end-effector stand-in the constraints were scored with)" if lifted
              else f"{who} is not lifted, so it has no 3D tracks")
    lines = [
        f"{_swatch(rgb_hex(TRACKS_RGB))} **tracks**: {tracks}{off('tracks')}",
        f"{_swatch(rgb_hex(XI0_RGB))} **xi0**: retargeted trajectory{off('xi0')}",
        f"{_swatch(rgb_hex(XI_OPT_RGB))} **xi\\***: optimized trajectory, the gripper follows it{off('xi_opt')}",
        f"{_swatch(rgb_hex(ITERATE_RGB))} **iterate k**: the Optimizer tab's iterate{off('iterates')}",
        f"{_swatch(rgb_hex(OTHERS_RGB))} **other rollouts**: the other lifted rollouts' tracks{off('others')}",
        f"{_swatch(rgb_hex(KEYPOINTS_RGB), '●')} **keypoints** of the observation, numbered{off('kp_labels')}",
    ]
    head = f"**Violation marks** ● on {who}'s path, one colour per constraint{off('marks')}:"
    by_c: dict[int, list[int]] = {}
    for m in marks:
        by_c.setdefault(m.constraint, []).append(m.t)
    rows = []
    for c, name in enumerate(constraint_names):
        ts = by_c.get(c)
        where = (f" — **t = {format_runs(ts, dash='–')}**" if ts else " — not violated" if scored and lifted
                 else "")
        rows.append(f"{_swatch(constraint_hex(c), '●')} `{name}`{where}")
    if not rows:
        rows = ["_no constraints yet_"]
    elif not (scored and lifted):
        rows.insert(0, f"_selection has not scored {who}_")
    return "  \n".join(lines) + "\n\n" + head + "  \n" + "  \n".join(rows)


class LayersPanel:
    """One browser's "Layers" folder: a checkbox per layer (`LAYERS`) and the legend.

    Args:
        gui: the browser's GUI API.
        order: where the folder sits in the control panel.
        on_shared: called with (key, value) when a shared layer's checkbox changes.
    """

    def __init__(self, gui: viser.GuiApi, *, order: float, on_shared: Callable[[str, bool], None]) -> None:
        self._on_shared = on_shared
        self._listeners: list[Callable[[str], None]] = []
        self._bound: dict[str, list] = {k: [] for k in LAYER_KEYS}
        self._lock = threading.RLock()
        self._syncing = False
        self.folder = gui.add_folder("Layers", order=order)
        with self.folder:
            self.checkboxes = {layer.key: gui.add_checkbox(layer.label, initial_value=layer.default)
                               for layer in LAYERS}
            self.legend = gui.add_markdown("")
        for key, box in self.checkboxes.items():
            box.on_update(lambda _ev, key=key, box=box: self._changed(key, bool(box.value)))

    def shown(self, key: str) -> bool:
        """Whether layer `key` is on in this browser."""
        return bool(self.checkboxes[key].value)

    def states(self) -> dict[str, bool]:
        """Every layer's state in this browser."""
        return {k: self.shown(k) for k in LAYER_KEYS}

    def set(self, key: str, value: bool) -> None:
        """Turn layer `key` on or off, as if its checkbox were clicked (listeners run if it changed)."""
        self.checkboxes[key].value = bool(value)

    def sync(self, key: str, value: bool) -> None:
        """Show `value` in the checkboxes of `key` without telling anyone (another browser changed a shared layer)."""
        with self._lock:
            self._syncing = True
            try:
                for box in [self.checkboxes[key], *self._bound[key]]:
                    if bool(box.value) != bool(value):
                        box.value = bool(value)
            finally:
                self._syncing = False

    def bind(self, key: str, checkbox) -> None:
        """Make another checkbox (e.g. in the Optimizer tab) a second toggle of layer `key`."""
        self._bound[key].append(checkbox)
        checkbox.value = self.shown(key)
        checkbox.on_update(lambda _ev: None if self._syncing else self.set(key, bool(checkbox.value)))

    def on_change(self, listener: Callable[[str], None]) -> None:
        """Call `listener(key)` whenever a layer of this browser is turned on or off."""
        self._listeners.append(listener)

    def _changed(self, key: str, value: bool) -> None:
        if self._syncing:
            return
        self.sync(key, value)  # the bound checkboxes follow
        layer = next(layer for layer in LAYERS if layer.key == key)
        if layer.shared:
            self._on_shared(key, value)
        for fn in list(self._listeners):
            fn(key)

    def remove(self) -> None:
        """Take the folder off the page."""
        self.folder.remove()
