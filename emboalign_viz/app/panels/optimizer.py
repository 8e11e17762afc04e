"""The optimizer panel: step through the Eq. 6 solve.

The objective and each constraint's cost per iteration, plotted (each constraint in its colour of the
3D view's legend); an iteration slider and step buttons (first / previous / next / last) that show the
trajectory at iteration k in this browser's scene (a line with frames along it, the "Optimizer iterate"
layer, which they turn on) and the violations at k; the solver's termination message and counts.
"""

from __future__ import annotations

import threading

import numpy as np
import viser

from emboalign_viz.app.panels.labels import PRIORITY
from emboalign_viz.app.panels.layers import CONSTRAINT_PALETTE, ITERATE_RGB
from emboalign_viz.app.program_edits import iterate_poses, trajectory_values
from emboalign_viz.app.state import AppState
from pipeline.core.geometry import matrix_to_quat_wxyz
from pipeline.core.types import OptimizeResult, Trajectory
from pipeline.selection.eq5 import format_runs

ITERATE_COLOR = ITERATE_RGB
PALETTE = CONSTRAINT_PALETTE  # the colours of the violation marks in the 3D view, by constraint order
X_NOT_TIME = {"x": {"time": False}}  # uPlot reads x as unix time unless told


def _fmt(x: float) -> str:
    return "∞" if not np.isfinite(x) else f"{x:.4g}"


def solver_markdown(res: OptimizeResult) -> str:
    """The termination message and the counts."""
    tr = res.trace
    p = tr.params
    lines = [f"**{'converged' if tr.success else 'stopped'}**: {tr.message}",
             f"iterations **{tr.nit}** · nfev **{tr.nfev}** · njev **{tr.njev}** · evaluator calls "
             f"**{p.get('evaluator_calls', '–')}** ({p.get('evaluated_configs', '–')} configurations) · "
             f"duration **{tr.duration_s * 1000:.0f} ms**",
             f"method `{p.get('method', '?')}` · lambda {p.get('lam', float('nan')):.4g} · "
             f"w_rot {p.get('w_rot', float('nan')):.4g} · ftol {p.get('ftol', float('nan')):.1e} · "
             f"maxiter {p.get('maxiter', '–')} · {len(p.get('free_timesteps', []))} free timestep(s)",
             f"objective {_fmt(tr.objective[0])} → {_fmt(tr.objective[-1])} over {len(tr.objective)} recorded "
             f"iterates (row 0 = xi0)"]
    return "  \n".join(lines)


def violations_markdown(res: OptimizeResult, k: int, values: np.ndarray | None, mask: np.ndarray | None) -> str:
    """Each constraint's cost at iterate k, and the timesteps in scope where it is violated."""
    tr = res.trace
    k = int(np.clip(k, 0, len(tr.objective) - 1))
    lines = [f"**Iterate {k}** of {len(tr.objective) - 1}: objective **{_fmt(tr.objective[k])}** "
             f"(fidelity {_fmt(tr.fidelity[k])})", "",
             "| constraint | cost at k | violated at t | max value |", "|---|---|---|---|"]
    for c, name in enumerate(tr.constraint_names):
        ts, vmax = "–", "–"
        if values is not None and mask is not None and c < values.shape[1]:
            v = values[:, c]
            bad = np.flatnonzero(mask[:, c] & (v > 0))
            nan = np.flatnonzero(mask[:, c] & np.isnan(v))
            if len(bad):
                ts = _ranges(bad.tolist())
                vmax = _fmt(float(np.max(v[bad])))
            if len(nan):
                ts = (ts if ts != "–" else "") + f" (NaN at {_ranges(nan.tolist())})"
        lines.append(f"| `{name}` | {_fmt(float(tr.constraint_costs[k, c]))} | {ts} | {vmax} |")
    return "\n".join(lines)


def _ranges(ts) -> str:
    return format_runs(ts, dash="–", empty="–")


class OptimizerPanel:
    """The "Optimizer" tab of one client, and its iterate in that client's scene.

    Args:
        gui: the GUI API to build in.
        scene: this client's scene API (the iterate is drawn under `prefix`).
        state: the app store.
        client_id: whose iteration this is.
        prefix: the client's scene subtree.
        overlays: the client's `ClientScene`: its "Optimizer iterate" layer shows the iterate, its
            labels place the iterate's label.
    """

    def __init__(self, gui: viser.GuiApi, scene: viser.SceneApi, state: AppState, client_id: int,
                 prefix: str, *, overlays) -> None:
        self.gui = gui
        self.scene_api = scene
        self.state = state
        self.client_id = client_id
        self.prefix = prefix
        self.k = 0
        self._lock = threading.RLock()
        self._updating = False
        self._result: OptimizeResult | None = None
        self._values: dict[int, np.ndarray] = {}
        self.line = None
        self.frames = None
        self._layers = overlays.layers
        self._labels = overlays.labels
        self.folder = gui.add_folder("Optimization", order=40)
        with self.folder:
            self.empty = gui.add_markdown("_the Optimize stage has not run_")
            self.summary = gui.add_markdown("", visible=False)
            self.slider = gui.add_slider("Iteration", min=0, max=1, step=1, initial_value=0, visible=False)
            self.first_button = gui.add_button("First", icon=viser.Icon.PLAYER_SKIP_BACK, visible=False)
            self.prev_button = gui.add_button("Previous", icon=viser.Icon.PLAYER_TRACK_PREV, visible=False)
            self.next_button = gui.add_button("Next", icon=viser.Icon.PLAYER_TRACK_NEXT, visible=False)
            self.last_button = gui.add_button("Last", icon=viser.Icon.PLAYER_SKIP_FORWARD, visible=False)
            self.show = gui.add_checkbox("Show iterate in the scene", initial_value=False, visible=False)
            self.violations = gui.add_markdown("", visible=False)
            self.objective_plot = gui.add_uplot((np.arange(2.0), np.zeros(2)), ({"label": "iteration"},
                                                {"label": "objective"}), title="objective per iteration",
                                                aspect=1.8, scales=X_NOT_TIME, visible=False)
            self.cost_plot = gui.add_uplot((np.arange(2.0), np.zeros(2)), ({"label": "iteration"}, {"label": "–"}),
                                           title="constraint cost per iteration", aspect=1.8, scales=X_NOT_TIME,
                                           visible=False)
        self.slider.on_update(lambda _: None if self._updating else self.set_iteration(int(self.slider.value)))
        self.first_button.on_click(lambda _: self.set_iteration(0))
        self.prev_button.on_click(lambda _: self.set_iteration(self.k - 1))
        self.next_button.on_click(lambda _: self.set_iteration(self.k + 1))
        self.last_button.on_click(lambda _: self.set_iteration(self.count - 1))
        self._layers.bind("iterates", self.show)
        self._layers.on_change(lambda key: self._draw_iterate() if key == "iterates" else None)
        self.update()

    @property
    def label(self):
        """The iterate's label in the scene (None while it is not shown)."""
        return self._labels.handles.get("iterate")

    @property
    def count(self) -> int:
        """How many optimizer iterates the last result holds (0 before Optimize ran)."""
        return 0 if self._result is None else int(len(self._result.trace.objective))

    def update(self) -> None:
        """The optimize stage's output changed (or went away): redraw the plots, keep k if it fits."""
        with self._lock:
            res = self.state.output("optimize")
            xi0 = self.state.output("retarget")
            has = res is not None and xi0 is not None
            self.empty.visible = not has
            for h in (self.summary, self.slider, self.first_button, self.prev_button, self.next_button,
                      self.last_button, self.show, self.violations, self.objective_plot, self.cost_plot):
                h.visible = has
            if not has:
                self._result = None
                self._values.clear()
                self._hide_iterate()
                return
            if res is not self._result:
                self._result = res
                self._values.clear()
                self.summary.content = solver_markdown(res)
                self._plots(res)
                self.k = self.count - 1  # start at the solution
            self._updating = True
            try:
                self.slider.max = max(self.count - 1, 1)
                self.slider.disabled = self.count < 2
                self.slider.value = self.k
            finally:
                self._updating = False
            self._show_k()

    def _plots(self, res: OptimizeResult) -> None:
        tr = res.trace
        x = np.arange(len(tr.objective), dtype=np.float64)
        obj_data = (x, np.nan_to_num(tr.objective, posinf=1e6), np.nan_to_num(tr.fidelity * tr.params.get("lam", 1.0),
                                                                               posinf=1e6))
        obj_series = ({"label": "iteration"}, {"label": "objective", "stroke": "#000000", "width": 2},
                      {"label": "lambda x fidelity", "stroke": "#2878ff", "width": 1})
        cost_data = (x,) + tuple(np.nan_to_num(tr.constraint_costs[:, c], posinf=1e6)
                                 for c in range(tr.constraint_costs.shape[1]))
        cost_series = ({"label": "iteration"},) + tuple(
            {"label": n, "stroke": PALETTE[c % len(PALETTE)], "width": 2} for c, n in enumerate(tr.constraint_names))
        if len(cost_data) < 2:
            cost_data, cost_series = (x, np.zeros_like(x)), ({"label": "iteration"}, {"label": "no constraints"})
        with self.folder:
            for attr, data, series, title in (("objective_plot", obj_data, obj_series, "objective per iteration"),
                                              ("cost_plot", cost_data, cost_series,
                                               "constraint cost per iteration")):
                old = getattr(self, attr)
                if len(old.series) == len(series):
                    old.series = series
                    old.data = data
                else:
                    setattr(self, attr, self.gui.add_uplot(data, series, title=title, aspect=1.8,
                                                           scales=X_NOT_TIME, order=old.order))
                    old.remove()

    def set_iteration(self, k: int) -> None:
        """Show iterate k (clipped to the trace) in the scene and its violations.

        Stepping through the iterates asks to see them, so the "Optimizer iterate" layer turns on.
        """
        with self._lock:
            if self._result is None:
                return
            self.k = int(np.clip(k, 0, self.count - 1))
            self._layers.set("iterates", True)
            self._updating = True
            try:
                self.slider.value = self.k
            finally:
                self._updating = False
            self._show_k()

    def iterate_trajectory(self, k: int | None = None) -> np.ndarray | None:
        """(T,4,4) gripper poses of iterate k (this client's k by default)."""
        xi0: Trajectory | None = self.state.output("retarget")
        if self._result is None or xi0 is None:
            return None
        k = self.k if k is None else k
        return iterate_poses(xi0, self._result.trace.iterates[k])

    def _values_at(self, k: int) -> np.ndarray | None:
        if k not in self._values:
            poses = self.iterate_trajectory(k)
            if poses is None:
                return None
            try:
                self._values[k] = trajectory_values(self.state.trial, poses)[0]
            except Exception:  # sandbox trouble: the table shows the trace's costs only
                return None
        return self._values[k]

    def _show_k(self) -> None:
        res = self._result
        values = self._values_at(self.k)
        mask = None
        prog = self.state.trial.program
        if prog is not None and prog.names == res.trace.constraint_names:
            mask = self.state.trial.scope_mask()
        self.violations.content = violations_markdown(res, self.k, values, mask)
        self._draw_iterate()

    def _draw_iterate(self) -> None:
        with self._lock:
            poses = self.iterate_trajectory()
            if poses is None or not self._layers.shown("iterates"):
                self._hide_iterate()
                return
            pos = poses[:, :3, 3].astype(np.float32)
            seg = np.stack([pos[:-1], pos[1:]], axis=1)
            step = max(1, len(poses) // 12)
            sub = poses[::step]
            wxyzs = np.stack([matrix_to_quat_wxyz(m[:3, :3]) for m in sub]).astype(np.float32)
            if self.line is None:
                self.line = self.scene_api.add_line_segments(f"{self.prefix}/opt_iterate/line", points=seg,
                                                             colors=ITERATE_COLOR, thickness=3.0,
                                                             thickness_units="screen")
            else:
                self.line.points = seg
            if self.frames is None or self.frames.batched_positions.shape[0] != len(sub):
                if self.frames is not None:
                    self.frames.remove()
                self.frames = self.scene_api.add_batched_axes(f"{self.prefix}/opt_iterate/frames",
                                                              batched_wxyzs=wxyzs, batched_positions=sub[:, :3, 3],
                                                              axes_length=0.02, axes_radius=0.0012)
            else:
                self.frames.batched_wxyzs = wxyzs
                self.frames.batched_positions = sub[:, :3, 3].astype(np.float32)
            for h in (self.line, self.frames):
                h.visible = True
            self._labels.set("iterate", f"iterate {self.k}", pos[-1], PRIORITY["iterate"])
            self._labels.place()

    def _hide_iterate(self) -> None:
        for h in (self.line, self.frames):
            if h is not None:
                h.visible = False
        if "iterate" in self._labels.placed:
            self._labels.clear("iterate")
            self._labels.place()

    def remove(self) -> None:
        """Take the tab and its scene objects off the page."""
        self.folder.remove()
        for h in (self.line, self.frames):
            if h is not None:
                try:
                    h.remove()
                except Exception:
                    pass
