"""Compare with...: this session (A) beside another stored session or another selection version of it (B).

The other run's xi0, xi* and its accepted rollout's lifted keypoint tracks are drawn in this browser's
scene in one colour (B_RGB; A keeps the layers' colours), its points at the current frame follow the
one time slider, and two plots follow it too: the accepted rollout's constraint cost at each timestep
(the selection's stored values) and the optimized trajectory's (the program evaluated along xi* in the
sandbox), A and B as two series with a cursor at the current frame. The decision table, cost, s_vis and
trajectory deltas come from `emboalign_viz.review.diff`, and one `rerun` command opens both recordings.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Callable

import numpy as np
import viser

from emboalign_viz.app.program_edits import trajectory_inputs
from emboalign_viz.app.state import AppState
from emboalign_viz.review.diff import DiffError, TrialDiff, diff_trials, format_diff
from emboalign_viz.review.live import stored_from_trial
from emboalign_viz.review.stored import READ, StoredTrial, load_stored
from emboalign_viz.store import SessionStore
from emboalign_viz.store.schema import SessionError
from pipeline.constraints import scope_mask
from pipeline.selection.spatial import grasped_mask

B_RGB = (150, 60, 210)  # the other run
B_TRACK_RGB = (200, 140, 240)
NONE = "–"
MAX_CHOICES = 40
X_TIME = {"x": {"time": False}}


def per_timestep_cost(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(T,) sum over constraints of the squared hinge at each timestep in scope (Eq. 2 before the sum over t)."""
    v = np.where(np.asarray(mask, dtype=bool), np.asarray(values, dtype=np.float64), -np.inf)
    h = np.maximum(v, 0.0)
    return np.nan_to_num(np.sum(h * h, axis=1), nan=np.inf)


def frame_plot(ya: np.ndarray | None, yb: np.ndarray | None, t: int):
    """(x, A, B, cursor) for a per-timestep plot: missing series are 0, non-finite values are clipped to the
    largest finite one, and the cursor series rises to the plot's top at frame t only (uPlot draws no
    NaN gaps reliably, and has no vertical marker of its own). None when both series are missing."""
    if ya is None and yb is None:
        return None
    n = max(len(y) for y in (ya, yb) if y is not None)
    cols = []
    for y in (ya, yb):
        c = np.zeros(n) if y is None else np.pad(np.asarray(y, dtype=np.float64), (0, n - len(y)))
        finite = c[np.isfinite(c)]
        cols.append(np.where(np.isfinite(c), c, finite.max() if finite.size else 0.0))
    top = max(float(cols[0].max()), float(cols[1].max()), 1e-12)
    cursor = np.zeros(n)
    cursor[min(max(int(t), 0), n - 1)] = top
    return np.arange(n, dtype=np.float64), cols[0], cols[1], cursor


def candidates(state: AppState) -> dict[str, str]:
    """What this session can be compared with: label -> spec (a session path, or this session's `@N`)."""
    out: dict[str, str] = {}
    session = state.session
    if session is None:
        return out
    sel = [r for r in session.records("selection") if r.state == "done"]
    for r in sel[:-1]:
        out[f"this session @ selection v{r.version} (eps {r.params.get('eps', '?')})"] = f"{session.path}@{r.version}"
    task = state.trial.config.task
    for s in SessionStore(session.path.parent).list():
        if s.session_id == session.session_id or s.task != task:
            continue
        out[f"{s.session_id} ({'success' if s.success else 'failure' if s.success is False else 'not run'})"] = str(s.path)
        if len(out) >= MAX_CHOICES:
            break
    return out


class ComparePanel:
    """The "Compare" tab of one browser."""

    def __init__(self, gui: viser.GuiApi, scene: viser.SceneApi, state: AppState, client_id: int, prefix: str,
                 notify: Callable[[str], None]) -> None:
        self.gui, self.scene, self.state, self.client_id = gui, scene, state, client_id
        self.prefix = f"{prefix}/compare"
        self._notify = notify
        self._lock = threading.RLock()
        self.other: StoredTrial | None = None
        self.diff: TrialDiff | None = None
        self._handles: dict[str, object] = {}
        self._series: dict[str, np.ndarray] = {}
        self._choices: dict[str, str] = {}
        self.folder = gui.add_folder("Compare with…", order=60)
        with self.folder:
            self.pick = gui.add_dropdown("Other run", [NONE], initial_value=NONE)
            self.go = gui.add_button("Compare", icon=viser.Icon.ARROWS_LEFT_RIGHT)
            self.refresh_button = gui.add_button("Refresh the list", icon=viser.Icon.REFRESH)
            self.clear_button = gui.add_button("Clear", visible=False)
            self.legend = gui.add_markdown("_pick another session of this task, or an earlier selection version of "
                                           "this one_")
            self.rollout_plot = gui.add_uplot((np.arange(2.0), np.zeros(2), np.zeros(2), np.zeros(2)),
                                              ({"label": "t"}, {"label": "A"}, {"label": "B"}, {"label": "frame"}),
                                              title="accepted rollout: constraint cost per timestep", aspect=1.8,
                                              scales=X_TIME, visible=False)
            self.opt_plot = gui.add_uplot((np.arange(2.0), np.zeros(2), np.zeros(2), np.zeros(2)),
                                          ({"label": "t"}, {"label": "A"}, {"label": "B"}, {"label": "frame"}),
                                          title="xi*: constraint cost per timestep", aspect=1.8, scales=X_TIME,
                                          visible=False)
            self.table = gui.add_markdown("")
            self.rerun = gui.add_markdown("")
        self.go.on_click(lambda _e: self.compare_with(self._choices.get(self.pick.value)))
        self.refresh_button.on_click(lambda _e: self.refresh_choices())
        self.refresh_choices()
        self.clear_button.on_click(lambda _e: self.clear())

    # ---- actions -------------------------------------------------------------------------------

    def update(self) -> None:
        """The session data changed: compare again if comparing (the list of runs refreshes on request)."""
        if self.other is not None:
            with self._lock:
                self._compute()

    def refresh_choices(self) -> None:
        """List the runs this session can be compared with."""
        try:
            self._choices = candidates(self.state)
        except (SessionError, OSError) as e:
            self._choices = {}
            self.legend.content = f"_cannot list the store: {e}_"
        options = [NONE] + list(self._choices)
        cur = self.pick.value
        self.pick.options = options
        self.pick.value = cur if cur in options else NONE

    def compare_with(self, spec: str | None) -> tuple[bool, str]:
        """Load the other run and draw it beside this one; (ok, message)."""
        if not spec:
            return False, "pick a run to compare with"
        try:
            other = load_stored(spec, stages=READ)
        except (SessionError, OSError, ValueError) as e:
            self._say(f"cannot open {spec}: {e}")
            return False, str(e)
        with self._lock:
            prev, self.other = self.other, other
            ok, msg = self._compute()
            if not ok:  # refused before anything was drawn: the earlier comparison (if any) stays
                self.other = prev
        return ok, msg

    def clear(self) -> None:
        """Stop comparing: remove B from the scene and the plots."""
        with self._lock:
            self.other, self.diff = None, None
            for h in self._handles.values():
                h.remove()
            self._handles.clear()
            for w in (self.rollout_plot, self.opt_plot, self.clear_button):
                w.visible = False
            self.table.content = self.rerun.content = ""

    def _say(self, text: str) -> None:
        self.legend.content = f"_{text}_"
        self._notify(text)

    # ---- drawing -------------------------------------------------------------------------------

    def _compute(self) -> tuple[bool, str]:
        trial = self.state.trial
        sid = self.state.session.session_id if self.state.session is not None else "this trial"
        a = stored_from_trial(trial, sid, self.state.session)
        try:
            self.diff = diff_trials(a, self.other)
        except DiffError as e:
            self._say(str(e))
            return False, str(e)
        self.table.content = "```\n" + format_diff(self.diff).replace("```", "'''") + "\n```"
        self.legend.content = (f"**A** = this session (the layers' colours) · **B** = `{self.other.label}` "
                               f"(purple: xi*, xi0 lighter, its accepted rollout's tracks lightest)")
        self.rerun.content = self._rerun_command(a)
        self._draw_b()
        self._series = {"rollout_a": self._rollout_cost(a), "rollout_b": self._rollout_cost(self.other),
                        "opt_a": self._opt_cost(a), "opt_b": self._opt_cost(self.other)}
        self.clear_button.visible = True
        self.redraw_frame()
        return True, "compared"

    def _rerun_command(self, a: StoredTrial) -> str:
        paths = []
        for st in (a, self.other):
            p = Path(st.path) / "recording.rrd" if st.path is not None else None
            if p is not None and p.is_file() and str(p) not in paths:
                paths.append(str(p))
        if not paths:
            return "_no Rerun recording for either run_"
        return "Open both in Rerun (one timeline): `rerun " + " ".join(paths) + "`"

    def _put(self, key: str, handle) -> None:
        old = self._handles.pop(key, None)
        if old is not None:
            old.remove()
        self._handles[key] = handle

    def _draw_b(self) -> None:
        b = self.other
        for key, traj, color in (("xi_opt", b.get("optimize").trajectory if b.get("optimize") else None, B_RGB),
                                 ("xi0", b.get("retarget"), tuple(min(255, c + 50) for c in B_RGB))):
            if traj is None:
                continue
            p = np.asarray(traj.T_world_ee)[:, :3, 3].astype(np.float32)
            if len(p) >= 2:
                self._put(key, self.scene.add_spline_catmull_rom(f"{self.prefix}/{key}", points=p, color=color,
                                                                 thickness=3.0, thickness_units="screen"))
        tr, _ = b.accepted_track()
        if tr is not None:
            xyz = np.asarray(tr.xyz, dtype=np.float32)
            segs = np.stack([xyz[:-1], xyz[1:]], axis=2).reshape(-1, 2, 3)
            segs = segs[np.isfinite(segs).all(axis=(1, 2))]
            if len(segs):
                self._put("tracks", self.scene.add_line_segments(f"{self.prefix}/tracks", points=segs, colors=B_TRACK_RGB,
                                                                 thickness=1.5, thickness_units="screen"))

    def _rollout_cost(self, st: StoredTrial) -> np.ndarray | None:
        sel, prog = st.get("selection"), st.get("constraints")
        acc = sel.selection.accepted if sel is not None else None
        cost = sel.cost(acc) if acc is not None else None
        if cost is None or prog is None:
            return None
        mask = scope_mask(prog, cost.values.shape[0], mode=st.config.scope_mode)
        return per_timestep_cost(cost.values, mask)

    def _opt_cost(self, st: StoredTrial) -> np.ndarray | None:
        opt, prog, kp = st.get("optimize"), st.get("constraints"), st.get("keypoints")
        if opt is None or prog is None or kp is None:
            return None
        grasped = grasped_mask(prog, kp.instance_ids)
        ee, kps = trajectory_inputs(opt.trajectory.T_world_ee, kp.xyz, grasped)
        try:
            res = self.state.trial.sandbox.evaluate(prog, ee, kps, grasped)  # untrusted code: only in the sandbox
        except Exception as e:
            self.legend.content += f" · xi* cost of {st.label} not evaluated: {type(e).__name__}: {e}"
            return None
        return per_timestep_cost(res.values, scope_mask(prog, ee.shape[0], mode=st.config.scope_mode))

    def redraw_frame(self) -> None:
        """Move B's current points and the plots' dots to this browser's frame."""
        if self.other is None or self.diff is None:
            return
        t = int(self.state.client(self.client_id).frame)
        tr, _ = self.other.accepted_track()
        if tr is not None:
            pts = np.asarray(tr.xyz[min(t, tr.xyz.shape[0] - 1)], dtype=np.float32)
            pts = pts[np.isfinite(pts).all(axis=1)]
            if len(pts) and "now" in self._handles:
                h = self._handles["now"]
                h.points = pts
                h.colors = np.tile(np.array(B_RGB, np.uint8), (len(pts), 1))
            elif len(pts):
                self._put("now", self.scene.add_point_cloud(f"{self.prefix}/now", points=pts, colors=B_RGB,
                                                            point_size=0.012, point_shape="circle"))
        titles = {"rollout": "accepted rollout: constraint cost per timestep", "opt": "xi*: constraint cost per timestep"}
        for plot, key in ((self.rollout_plot, "rollout"), (self.opt_plot, "opt")):
            data = frame_plot(self._series.get(f"{key}_a"), self._series.get(f"{key}_b"), t)
            if data is None:
                plot.visible = False
                continue
            x, ya, yb, cursor = data
            plot.data = (x, ya, yb, cursor)
            plot.series = ({"label": "t"}, {"label": "A", "stroke": "#1f77b4", "width": 2},
                           {"label": "B", "stroke": "rgb(%d,%d,%d)" % B_RGB, "width": 2},
                           {"label": "frame", "stroke": "#888888", "width": 1})
            i = min(t, len(x) - 1)
            plot.title = f"{titles[key]} · t = {i}: A {ya[i]:.3g}, B {yb[i]:.3g}"
            plot.visible = True

    def remove(self) -> None:
        self.clear()
        self.folder.remove()
