"""The rollouts panel: why was a rollout rejected?

The N candidates as a gallery at the shared frame, each with s_vis, its rank, its spatial cost against
eps and its decision in words; the selected rollout's frame with its tracked 2D keypoints; and the
evidence for each failure mode (depth fit, tracking, rigid fit, first-frame and camera motion).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import viser

from emboalign_viz.app.panels.why import WhyPanel, badge
from emboalign_viz.app.state import AppState
from emboalign_viz.review.live import ExplainCache
from pipeline.core.types import Grasp, RolloutCost, Track2D, Track3D
from pipeline.retarget.rigid import retarget
from pipeline.selection.eq5 import format_runs
from pipeline.selection.spatial import grasped_mask

STATUS_BGR = {"accepted": (60, 180, 40), "rejected": (50, 60, 220), "not-lifted": (150, 150, 150),
              "fallback": (0, 160, 230), "pending": (120, 120, 120)}
STATUS_RGB = {k: (v[2], v[1], v[0]) for k, v in STATUS_BGR.items()}
THUMB_W = 96
GALLERY_COLUMNS = 4


@dataclass(frozen=True)
class RolloutRow:
    """What the gallery says about one rollout."""

    rollout: int
    rank: int | None
    s_vis: float | None
    cost: float | None
    eps: float
    status: str  # Decision.status, or "pending" before selection ran
    reason: str


def rollout_rows(state: AppState) -> list[RolloutRow]:
    """One row per rollout, in rank order once plausibility ran (rollout order before)."""
    rs = state.output("rollouts")
    if rs is None:
        return []
    eps = float(state.trial.config.eps)
    sel = state.output("selection")
    if sel is not None:
        return [RolloutRow(d.rollout, d.rank, d.s_vis, d.cost, sel.selection.eps, d.status, d.reason)
                for d in sel.selection.decisions]
    scores = state.output("plausibility")
    if scores is not None:
        s = scores.plausibility.s_vis
        order = np.argsort(s, kind="stable")
        return [RolloutRow(int(i), r, float(s[i]), None, eps, "pending", "selection has not run")
                for r, i in enumerate(order)]
    return [RolloutRow(i, None, None, None, eps, "pending", "plausibility has not run") for i in range(rs.count)]


def option_label(row: RolloutRow) -> str:
    """The gallery dropdown label of a rollout: its index, rank and status."""
    rank = "" if row.rank is None else f" · rank {row.rank}"
    return f"rollout {row.rollout}{rank} · {row.status}"


def violation_timesteps(cost: RolloutCost | None) -> dict[str, tuple[int, ...]]:
    """Constraint name -> the timesteps in scope where it is violated."""
    if cost is None:
        return {}
    return {v.constraint: tuple(v.timesteps) for v in cost.violations if v.timesteps}


def violated_at(cost: RolloutCost | None, t: int) -> list[str]:
    """The names of the constraints a rollout violates at frame t."""
    return [name for name, ts in violation_timesteps(cost).items() if t in ts]


def draw_tracks(frame: np.ndarray, track: Track2D | None, t: int, *, highlight: bool = False,
                scale: int = 2) -> np.ndarray:
    """The frame (RGB) upscaled, with each keypoint's position at t, its index and recent path.

    Visible points are green circles, points the tracker lost are red crosses; a red border marks a
    frame where a constraint is violated.
    """
    img = cv2.resize(np.ascontiguousarray(frame[..., ::-1]), None, fx=scale, fy=scale,
                     interpolation=cv2.INTER_NEAREST)
    if track is not None:
        t = int(np.clip(t, 0, track.uv.shape[0] - 1))
        for k in range(track.uv.shape[1]):
            path = track.uv[max(0, t - 8):t + 1, k] * scale
            if np.isfinite(path).all() and len(path) > 1:
                cv2.polylines(img, [path.astype(np.int32).reshape(-1, 1, 2)], False, (255, 200, 0), 1,
                              cv2.LINE_AA)
            u, v = track.uv[t, k] * scale
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            p = (int(round(u)), int(round(v)))
            if track.visible[t, k]:
                cv2.circle(img, p, 5, (0, 230, 0), 2, cv2.LINE_AA)
            else:
                cv2.drawMarker(img, p, (0, 0, 255), cv2.MARKER_TILTED_CROSS, 10, 2)
            cv2.putText(img, str(k), (p[0] + 6, p[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                        cv2.LINE_AA)
    if highlight:
        cv2.rectangle(img, (1, 1), (img.shape[1] - 2, img.shape[0] - 2), (0, 0, 255), 4)
    cv2.putText(img, f"t = {t}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2, cv2.LINE_AA)
    return img[..., ::-1].copy()


def gallery_image(frames: list[np.ndarray], rows: list[RolloutRow], t: int, selected: int | None,
                  badges: dict[int, str] | None = None) -> np.ndarray:
    """Thumbnails of every rollout at frame t, in rank order, bordered by decision colour; under each, its
    index, rank and decision, and (`badges`) what would change the decision."""
    badges = badges or {}
    lab_h = 28 if badges else 16
    if not frames:
        return np.zeros((8, 8, 3), np.uint8)
    h0, w0 = frames[0].shape[1:3]
    th = int(round(THUMB_W * h0 / w0))
    cols = min(GALLERY_COLUMNS, len(rows))
    nrows = (len(rows) + cols - 1) // cols
    out = np.full((nrows * (th + lab_h + 2), cols * (THUMB_W + 4), 3), 255, np.uint8)
    for j, row in enumerate(rows):
        r, c = divmod(j, cols)
        clip = frames[row.rollout]
        f = clip[int(np.clip(t, 0, clip.shape[0] - 1))]
        thumb = cv2.resize(np.ascontiguousarray(f[..., ::-1]), (THUMB_W, th), interpolation=cv2.INTER_AREA)
        color = STATUS_BGR.get(row.status, (120, 120, 120))
        bw = 4 if row.rollout == selected else 2
        cv2.rectangle(thumb, (0, 0), (THUMB_W - 1, th - 1), (0, 0, 0) if row.rollout == selected else color, bw)
        y, x = r * (th + lab_h + 2), c * (THUMB_W + 4) + 2
        out[y:y + th, x:x + THUMB_W] = thumb[..., ::-1]
        text = f"#{row.rollout} {row.status[:3]}"
        if row.rank is not None:
            text = f"#{row.rollout} r{row.rank} {row.status[:3]}"
        label = np.full((lab_h, THUMB_W, 3), 255, np.uint8)
        cv2.putText(label, text, (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, STATUS_RGB.get(row.status, (0, 0, 0)),
                    1, cv2.LINE_AA)
        if badges.get(row.rollout):
            cv2.putText(label, badges[row.rollout][:18], (2, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.34, (70, 70, 70), 1,
                        cv2.LINE_AA)
        out[y + th:y + th + lab_h, x:x + THUMB_W] = label
    return out


def residual_map_image(residual: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """|alpha D_hat + beta - D| as a colour map (black where not used in the fit)."""
    res = np.asarray(residual, dtype=np.float64)
    ok = np.isfinite(res)
    vmax = vmax or (float(np.percentile(res[ok], 99)) if ok.any() else 1.0) or 1.0
    u8 = (np.clip(np.where(ok, res, 0.0) / vmax, 0, 1) * 255).astype(np.uint8)
    img = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)[..., ::-1].copy()
    img[~ok] = 0
    return img


def rigid_fit_residual(track3d: Track3D, object_kp: np.ndarray) -> np.ndarray:
    """(T,) per-frame rigid-fit RMS residual (metres) of the grasped object's keypoints; inf if unfittable."""
    identity = Grasp(T_world_grasp=np.eye(4), width=0.0, quality=0.0, object_name="", contacts=np.zeros((2, 3)),
                     candidates=0, backend="")
    return np.asarray(retarget(track3d, np.asarray(object_kp, dtype=bool), identity).fit_residual)


def _fmt(x: float | None, spec: str = ".4g") -> str:
    return "–" if x is None or not np.isfinite(x) else format(x, spec)


def decision_markdown(row: RolloutRow | None, cost: RolloutCost | None) -> str:
    """The decision in words and numbers, and each violated constraint with its timesteps."""
    if row is None:
        return "_no rollout selected_"
    head = f"### Rollout {row.rollout}: {row.status}\n"
    nums = (f"rank **{_fmt(row.rank, 'd') if row.rank is not None else '–'}** · s_vis **{_fmt(row.s_vis)}** · "
            f"cost **{_fmt(row.cost)}** vs eps **{row.eps:.4g}**")
    if row.cost is not None and row.eps > 0:
        nums += f" ({row.cost / row.eps:.2f}× eps)"
    lines = [head, nums, "", f"> {row.reason}"]
    if cost is not None and cost.violations:
        lines += ["", "| constraint | timesteps violated | max value | cost |", "|---|---|---|---|"]
        for v in sorted(cost.violations, key=lambda v: -v.cost):
            ts = _ranges(v.timesteps)
            lines.append(f"| `{v.constraint}` | {ts} | {v.max_value:.4g} | {v.cost:.4g} |")
    if cost is not None and cost.errors:
        lines += ["", "**Constraint errors:** " + "; ".join(f"`{k}`: {e}" for k, e in cost.errors.items())]
    return "\n".join(lines)


def _ranges(ts) -> str:
    return format_runs(ts, dash="–", empty="–")


def evidence_markdown(track2d: Track2D | None, track3d: Track3D | None, diag, rigid: np.ndarray | None,
                      t: int) -> str:
    """Numbers behind each failure mode for one rollout, at frame t where it is per-frame."""
    lines = []
    if track3d is not None:
        fit = track3d.depth_fit
        lines.append(f"**Depth fit** ({fit.space}): alpha {fit.alpha:.4g}, beta {fit.beta:.4g} m, residual RMSE "
                     f"**{fit.residual_rmse * 1000:.2f} mm**, inliers {fit.inlier_fraction * 100:.0f}%")
    else:
        lines.append("**Depth fit**: not lifted")
    if rigid is not None and len(rigid):
        tt = int(np.clip(t, 0, len(rigid) - 1))
        finite = rigid[np.isfinite(rigid)]
        worst = f"{np.max(finite) * 1000:.2f} mm" if finite.size else "–"
        n_bad = int(np.sum(~np.isfinite(rigid)))
        lines.append(f"**Rigid fit** (grasped object): {_fmt(rigid[tt] * 1000, '.2f')} mm at t = {tt}, worst {worst}"
                     + (f", {n_bad} frame(s) unfittable" if n_bad else ""))
    if diag is not None:
        lines.append(f"**First frame** vs observation: mean |ΔRGB| **{diag.first_frame_error:.3f}** · "
                     f"**camera motion** max **{diag.camera_motion_max_px:.2f} px**"
                     f" (at t = {min(t, len(diag.camera_motion_px) - 1)}: "
                     f"{diag.camera_motion_px[min(t, len(diag.camera_motion_px) - 1)]:.2f} px)")
    if track2d is not None:
        tt = int(np.clip(t, 0, track2d.uv.shape[0] - 1))
        lines += ["", f"**Tracking** ({track2d.backend}): forward-backward error and visibility per keypoint", "",
                  "| kp | fb err @t (px) | fb err max (px) | visible @t | visible % |", "|---|---|---|---|---|"]
        for k in range(track2d.uv.shape[1]):
            fb = track2d.fb_error[:, k]
            lines.append(f"| {k} | {_fmt(fb[tt], '.2f')} | {_fmt(np.nanmax(fb) if np.isfinite(fb).any() else None, '.2f')}"
                         f" | {'yes' if track2d.visible[tt, k] else '**no**'} | {track2d.visible[:, k].mean() * 100:.0f} |")
    else:
        lines.append("**Tracking**: not tracked (selection tracks rollouts on demand, in rank order)")
    return "\n\n".join(lines[:3]) + ("\n" + "\n".join(lines[3:]) if len(lines) > 3 else "")


class RolloutsPanel:
    """The "Rollouts" folder of one client.

    Args:
        gui: GUI API to build in.
        state: the app store.
        client_id: whose selection and frame this panel shows.
        on_select: called with the rollout index when the user picks one (the view redraws).
    """

    def __init__(self, gui: viser.GuiApi, state: AppState, client_id: int,
                 on_select: Callable[[int], None], notify: Callable[[str], None] | None = None) -> None:
        self.state = state
        self.client_id = client_id
        self._on_select = on_select
        self._rows: list[RolloutRow] = []
        self._rigid: dict[int, np.ndarray] = {}
        self._updating = False
        self.folder = gui.add_folder("Rollouts", order=20)
        with self.folder:
            self.empty = gui.add_markdown("_no rollouts yet: press **Next step** until Rollouts is done_")
            self.gallery = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="candidates (rank order)",
                                         visible=False)
            self.summary = gui.add_markdown("", visible=False)
            self.select = gui.add_dropdown("Rollout", ["–"], initial_value="–", visible=False)
            self.decision = gui.add_markdown("", visible=False)
            self.frame_image = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="selected rollout",
                                             visible=False)
        self.evidence_folder = gui.add_folder("Evidence", order=21, expand_by_default=False)
        with self.evidence_folder:
            self.evidence = gui.add_markdown("_select a lifted rollout_")
            self.residual = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="depth-fit residual |αD̂+β − D|",
                                          visible=False)
            self.residual_text = gui.add_markdown("", visible=False)
        self.explain_cache = ExplainCache()
        self.badges: dict[int, str] = {}
        self.why = WhyPanel(gui, state, client_id, notify or (lambda _m: None), self.explain_cache)
        self.select.on_update(self._picked)

    def _picked(self, _event) -> None:
        if self._updating:
            return
        val = self.select.value
        for row in self._rows:
            if option_label(row) == val:
                self._on_select(row.rollout)
                return

    # ---- redraw --------------------------------------------------------------------------------

    def update(self) -> None:
        """Redraw everything that depends on the session data (after a stage ran)."""
        self._rows = rollout_rows(self.state)
        self._rigid.clear()
        self.badges = self._badges()
        has = bool(self._rows)
        self.empty.visible = not has
        for h in (self.gallery, self.summary, self.select, self.decision, self.frame_image):
            h.visible = has
        if not has:
            return
        sel = self.state.output("selection")
        if sel is not None:
            s = sel.selection
            acc = "none" if s.accepted is None else f"**rollout {s.accepted}**"
            lifted = len(s.lifted_order)
            self.summary.content = (f"Accepted: {acc} · eps = {s.eps:.4g} · lifted {lifted} of {len(s.order)} "
                                    f"(Eq. 5: rank by s_vis, accept the first with cost ≤ eps)")
        else:
            self.summary.content = f"{len(self._rows)} candidates · selection not run yet"
        self.redraw_selection()

    def redraw_selection(self) -> None:
        """Redraw what depends on the selected rollout (and the frame)."""
        if not self._rows:
            return
        i = self.state.selected_rollout(self.client_id)
        labels = [option_label(r) for r in self._rows]
        row = next((r for r in self._rows if r.rollout == i), None)
        self._updating = True
        try:
            self.select.options = labels
            if row is not None:
                self.select.value = option_label(row)
        finally:
            self._updating = False
        cost = self._cost(i)
        self.decision.content = decision_markdown(row, cost)
        self._draw_residual(i)
        self.why.update()
        self.redraw_frame()

    def redraw_frame(self) -> None:
        """Redraw what depends on the frame: the gallery, the overlay, the per-frame evidence."""
        rs = self.state.output("rollouts")
        if rs is None or not self._rows:
            return
        cs = self.state.client(self.client_id)
        i = self.state.selected_rollout(self.client_id)
        t = cs.frame
        frames = [r.frames for r in rs.rollouts]
        self.gallery.image = gallery_image(frames, self._rows, t, i, self.badges)
        if i is None:
            return
        tr2 = self._track2d(i)
        cost = self._cost(i)
        self.frame_image.image = draw_tracks(frames[i][min(t, frames[i].shape[0] - 1)], tr2, t,
                                             highlight=bool(violated_at(cost, t)))
        bad = violated_at(cost, t)
        self.frame_image.label = (f"rollout {i}, t = {t}" + (f" — violates {', '.join(bad)}" if bad else ""))
        self.evidence.content = evidence_markdown(tr2, self._track3d(i), self._diag(i), self._rigid_for(i), t)

    def _draw_residual(self, i: int | None) -> None:
        tr3 = self._track3d(i) if i is not None else None
        if tr3 is None:
            self.residual.visible = False
            self.residual_text.visible = False
            return
        fit = tr3.depth_fit
        self.residual.image = residual_map_image(fit.residual_map)
        self.residual.visible = True
        ok = np.isfinite(fit.residual_map)
        p99 = float(np.percentile(fit.residual_map[ok], 99)) if ok.any() else float("nan")
        self.residual_text.content = (f"RMSE {fit.residual_rmse * 1000:.2f} mm · 99th percentile {p99 * 1000:.2f} mm"
                                      f" (colour scale 0 – {p99 * 1000:.1f} mm) · pixels used {ok.mean() * 100:.0f}%")
        self.residual_text.visible = True

    # ---- data lookups --------------------------------------------------------------------------

    def _badges(self) -> dict[int, str]:
        try:
            ex = self.explain_cache.get(self.state.trial)
        except Exception:  # the Why folder says what went wrong; the gallery just shows no badges
            return {}
        return {} if ex is None else {w.rollout: badge(w) for w in ex.rollouts}

    def _cost(self, i: int | None) -> RolloutCost | None:
        sel = self.state.output("selection")
        return None if sel is None or i is None else sel.cost(i)

    def _track2d(self, i: int) -> Track2D | None:
        tr = self.state.trial.outputs.get("tracking")
        return None if tr is None else tr.get(i)

    def _track3d(self, i: int) -> Track3D | None:
        tr = self.state.trial.outputs.get("depth")
        return None if tr is None else tr.get(i)

    def _diag(self, i: int):
        scores = self.state.output("plausibility")
        if scores is None:
            return None
        return next((d for d in scores.diagnostics if d.rollout == i), None)

    def _rigid_for(self, i: int) -> np.ndarray | None:
        if i in self._rigid:
            return self._rigid[i]
        tr3 = self._track3d(i)
        prog = self.state.trial.program
        kp = self.state.trial.outputs.get("keypoints")
        if tr3 is None or prog is None or kp is None:
            return None
        try:
            self._rigid[i] = rigid_fit_residual(tr3, grasped_mask(prog, kp.instance_ids))
        except ValueError:
            self._rigid[i] = None
        return self._rigid[i]

    def remove(self) -> None:
        """Take the tab's folders off the page."""
        self.folder.remove()
        self.evidence_folder.remove()
        self.why.remove()
