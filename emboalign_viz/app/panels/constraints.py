"""The constraints panel: edit the VLM's constraints live.

Each constraint with its docstring, scope (goal / path, stage, and the scope mode in force), an on/off
toggle, its cost for every lifted rollout and a plot of its violation over time for the selected
rollout and for xi0 / xi*; the program in a code editor with "Apply"; eps and lambda; a diff against
the previous version and against the original VLM program; every version. Applying queues a
`program_edits.ProgramEdit` on the store's worker (`AppState.submit_program_edit`); this panel only
reads the store and redraws.
"""

from __future__ import annotations

import threading
from typing import Callable

import numpy as np
import viser

from emboalign_viz.app.program_edits import (
    EditResult,
    ProgramEdit,
    diff_markdown,
    original_program,
    parent_program,
    trajectory_values,
    unified_diff,
)
from emboalign_viz.app.state import AppState
from pipeline.constraints import scope_mask, stage_windows
from pipeline.core.types import ConstraintProgram, ConstraintSpec

DIFF_TARGETS = ("previous version", "original VLM program", "editor draft")
SERIES_COLORS = {"rollout": "#1f77b4", "xi0": "#2878ff", "xi*": "#ff8c00", "zero": "#999999"}
PLOT_CAP = 1e3  # |values| beyond this (and inf) are drawn at the cap; NaN at 0 and listed in words
X_NOT_TIME = {"x": {"time": False}}  # uPlot reads x as unix time unless told


def _md(text: str) -> str:
    return text.replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;").replace("\n", " ")


def _fmt(x: float | None) -> str:
    if x is None:
        return "–"
    if not np.isfinite(x):
        return "∞" if x > 0 else "NaN"
    return f"{x:.4g}"


def scope_text(spec: ConstraintSpec, program: ConstraintProgram, T: int, mode: str) -> str:
    """e.g. 'goal of stage 1 → t = 23 (scoped)' or 'path of stage 1 → every t (uniform mode)'."""
    kind = "goal" if spec.scope == "goal" else ("path" if spec.scope == "path" else spec.scope)
    head = f"{kind} of stage {spec.stage}"
    if mode == "uniform" or spec.scope == "uniform":
        return f"{head} → every t = 0–{T - 1} (**uniform** mode: Eq. 2 as printed)"
    lo, hi = stage_windows(program, T)[min(max(spec.stage, 1), program.num_stages) - 1]
    where = f"t = {hi - 1}" if spec.scope == "goal" else f"t = {lo}–{hi - 1}"
    return f"{head} → {where} (**scoped** mode)"


def constraint_markdown(spec: ConstraintSpec, program: ConstraintProgram, T: int, mode: str) -> str:
    """One constraint: name, docstring, scope, state and error (with its line)."""
    state = "on" if spec.enabled else "**off** (costs nothing; still plotted)"
    lines = [f"**`{spec.name}`** (line {spec.lineno}) · {state}", f"_{_md(spec.doc) or 'no docstring'}_",
             f"scope: {scope_text(spec, program, T, mode)}"]
    if spec.error:
        lines.append(f"⚠ **error:** `{_md(spec.error)}` (excluded from costs)")
    return "  \n".join(lines)


def selection_snapshot(sel) -> tuple[dict[int, str], dict[int, float]]:
    """(status, total cost) of every rollout of a selection output."""
    return ({d.rollout: d.status for d in sel.selection.decisions}, {c.rollout: float(c.total) for c in sel.costs})


def costs_markdown(state: AppState, before: tuple[dict[int, str], dict[int, float]] | None) -> str:
    """Rollouts (rank order) x constraints: each constraint's cost, the total, the decision, and what
    changed against `before` (the previous selection's snapshot)."""
    sel = state.output("selection")
    prog = state.trial.program
    if prog is None:
        return "_no program yet_"
    if sel is None:
        st = state.trial.state("selection")
        return f"_selection is {st}: no costs under v{prog.version} yet_"
    names = prog.names
    short = [f"c{j + 1}" for j in range(len(names))]
    head = ["| rollout | rank | " + " | ".join(short) + " | total | decision |",
            "|---" * (len(names) + 4) + "|"]
    lines = []
    for d in sel.selection.decisions:
        cost = sel.cost(d.rollout)
        change = ""
        if before is not None:
            was, was_cost = before[0].get(d.rollout), before[1].get(d.rollout)
            if d.status == "accepted" and was != "accepted":
                change = " ★ **newly accepted**"
            elif d.status == "rejected" and was in ("accepted", "fallback"):
                change = " ✗ **newly rejected**"
            elif was_cost is not None and cost is not None and was_cost != cost.total:
                change = f" (was {_fmt(was_cost)})"
        if cost is None:
            cells = ["–"] * len(names)
            total = "not lifted"
        else:
            cells = [_fmt(cost.per_constraint.get(n)) for n in names]
            total = _fmt(cost.total)
        lines.append(f"| {d.rollout} | {d.rank} | " + " | ".join(cells) + f" | {total}{change} | {d.status} |")
    legend = " · ".join(f"c{j + 1} = `{n}`" for j, n in enumerate(names))
    acc = "none" if sel.selection.accepted is None else f"rollout {sel.selection.accepted}"
    return (f"Costs under **v{prog.version}**, eps = {sel.selection.eps:.4g}; accepted: **{acc}**\n\n"
            + "\n".join(head + lines) + f"\n\n{legend}")


def versions_markdown(programs: list[ConstraintProgram], active: ConstraintProgram | None) -> str:
    """Every program version, newest first, with its origin, parent, disabled constraints and errors."""
    lines = ["| version | origin | from | off | errors |", "|---|---|---|---|---|"]
    for p in reversed(programs):
        off = ", ".join(c.name for c in p.constraints if not c.enabled) or "–"
        errs = sum(1 for c in p.constraints if c.error) + (1 if p.program_error else 0)
        mark = " **(active)**" if active is not None and p.version == active.version else ""
        lines.append(f"| v{p.version}{mark} | {p.origin} | {'v' + str(p.parent_version) if p.parent_version else '–'}"
                     f" | {_md(off)} | {errs or '–'} |")
    return "\n".join(lines)


class ConstraintsPanel:
    """The "Constraints" tab of one client.

    Args:
        gui: the GUI API to build in.
        state: the app store.
        client_id: whose selected rollout the violation plot shows, and whose edits are "ours".
        notify: shows a short message to this client.
    """

    def __init__(self, gui: viser.GuiApi, state: AppState, client_id: int,
                 notify: Callable[[str], None]) -> None:
        self.gui = gui
        self.state = state
        self.client_id = client_id
        self._notify_user = notify
        self._lock = threading.RLock()
        self._synced_source: str | None = None  # what the editor was last set to from the store
        self._synced_eps: float | None = None
        self._synced_lam: float | None = None
        self._spec_names: tuple[str, ...] = ()
        self._rows: list[tuple[viser.GuiMarkdownHandle, viser.GuiCheckboxHandle]] = []
        self._toggling = False
        self._traj_values: dict[tuple, tuple[np.ndarray, dict]] = {}
        self.last_result: EditResult | None = None
        self._sel_key: int | None = None  # the selection output shown, and the one before it
        self._sel_now: tuple[dict[int, str], dict[int, float]] | None = None
        self._sel_before: tuple[dict[int, str], dict[int, float]] | None = None

        self.folder = gui.add_folder("Program", order=30)
        with self.folder:
            self.header = gui.add_markdown("_no constraint program yet_")
            self.eps = gui.add_number("eps", initial_value=float(state.trial.config.eps), min=0.0, step=1e-4,
                                      hint="selection threshold on the spatial cost (m^2)")
            self.lam = gui.add_number("lambda", initial_value=float(state.trial.config.optimize.lam), min=0.0,
                                      step=0.1, hint="weight of the fidelity term of Eq. 6")
            self.editor = gui.add_text("Program", "", multiline=True,
                                       hint="def name(end_effector, keypoints) -> float; <= 0 is satisfied")
            self.apply_button = gui.add_button("Apply", icon=viser.Icon.CHECK, color="blue")
            self.reset_button = gui.add_button("Reset editor to the active version", icon=viser.Icon.REFRESH)
            self.status = gui.add_markdown("")
        self.list_folder = gui.add_folder("Constraints", order=31)
        with self.list_folder:
            self.mode_text = gui.add_markdown("")
            self.program_error = gui.add_markdown("", visible=False)
        self.costs_folder = gui.add_folder("Costs per rollout", order=32)
        with self.costs_folder:
            self.costs = gui.add_markdown("")
        self.plot_folder = gui.add_folder("Violation over time", order=33)
        with self.plot_folder:
            self.plot_pick = gui.add_dropdown("Constraint", ["–"], initial_value="–")
            self.plot = gui.add_uplot(
                (np.arange(2, dtype=np.float64), np.zeros(2)), ({"label": "t"}, {"label": "–"}),
                title="constraint value (> 0 violated)", aspect=1.6, scales=X_NOT_TIME)
            self.plot_text = gui.add_markdown("")
        self.diff_folder = gui.add_folder("Diff and versions", order=34, expand_by_default=False)
        with self.diff_folder:
            self.diff_pick = gui.add_dropdown("Against", DIFF_TARGETS, initial_value=DIFF_TARGETS[0])
            self.diff = gui.add_markdown("")
            self.versions = gui.add_markdown("")
        self.apply_button.on_click(lambda ev: self.apply(client=ev.client))
        self.reset_button.on_click(lambda _: self.reset_editor())
        self.plot_pick.on_update(lambda _: self.redraw_plot())
        self.diff_pick.on_update(lambda _: self.redraw_diff())
        self.update()

    # ---- user actions -------------------------------------------------------------------------

    def apply(self, client=None) -> tuple[bool, str]:
        """Queue the editor's program, eps and lambda as one edit (the worker applies it)."""
        edit = ProgramEdit(source=self.editor.value, eps=float(self.eps.value), lam=float(self.lam.value),
                           client_id=self.client_id)
        ok, msg = self.state.submit_program_edit(edit)
        self.status.content = "_applying: compiling in the sandbox, then costs, selection and optimization…_" \
            if ok else f"_{msg}_"
        if not ok:
            self._notify_user(msg)
        return ok, msg

    def toggle(self, name: str, enabled: bool) -> tuple[bool, str]:
        """Switch one constraint on or off: a new version of the active program."""
        prog = self.state.trial.program
        if prog is None:
            return False, "no program"
        off = {c.name for c in prog.constraints if not c.enabled}
        (off.discard if enabled else off.add)(name)
        ok, msg = self.state.submit_program_edit(ProgramEdit(disabled=frozenset(off), client_id=self.client_id))
        self.status.content = f"_switching `{name}` {'on' if enabled else 'off'}…_" if ok else f"_{msg}_"
        return ok, msg

    def reset_editor(self) -> None:
        """Put the active program, eps and lambda back into the editor (drops the draft)."""
        prog = self.state.trial.program
        with self._lock:
            self._synced_source = prog.source if prog is not None else ""
            self.editor.value = self._synced_source
            self.eps.value = self._synced_eps = float(self.state.trial.config.eps)
            self.lam.value = self._synced_lam = float(self.state.trial.config.optimize.lam)
        self.redraw_diff()

    # ---- store -> panel -----------------------------------------------------------------------

    def edit_applied(self, result: EditResult) -> None:
        """An edit was applied (by this browser or another): redraw and say what changed."""
        with self._lock:
            self.last_result = result
            mine = result.edit.client_id == self.client_id
            self.update()
            who = "" if mine else " (applied from another browser)"
            text = result.summary() + who
            self.status.content = ("**Applied:** " if result.recomputed else "**Stored, not recomputed:** ") + _md(text)
            if not result.recomputed:
                self.status.content += "  \n_the program has no constraint that compiles: fix it and Apply again_"
            draft = self.editor.value != (self.state.trial.program.source if self.state.trial.program else "")
            if not mine and draft:
                self.status.content += "  \n_your editor holds a draft that differs from the active version (kept)_"
        self._notify_user(text)

    def update(self) -> None:
        """Redraw everything from the store (a stage ran, or an edit was applied)."""
        with self._lock:
            st = self.state
            prog = st.trial.program
            self._sync_inputs(prog)
            cfg = st.trial.config
            T = st.n_frames()
            if prog is None:
                self.header.content = "_no constraint program yet: run the Constraints stage_"
                self.mode_text.content = ""
                self._rebuild_rows(None, T, cfg.scope_mode)
                self.costs.content = "_no program yet_"
                self.versions.content = ""
                self.diff.content = ""
                self.redraw_plot()
                return
            sel = st.output("selection")
            if sel is not None and id(sel) != self._sel_key:
                self._sel_before, self._sel_now, self._sel_key = self._sel_now, selection_snapshot(sel), id(sel)
            self.costs.content = costs_markdown(st, self._sel_before)  # first: what an edit waits for
            parent = f", edited from v{prog.parent_version}" if prog.parent_version else ""
            self.header.content = (f"Program **v{prog.version}** ({prog.origin}, {prog.backend}{parent}) · "
                                   f"{len(prog.constraints)} constraints · {len(st.trial.programs)} version(s) · "
                                   f"eps **{cfg.eps:.4g}** · lambda **{cfg.optimize.lam:.4g}**")
            self.mode_text.content = (f"Scope mode in force: **{cfg.scope_mode}** "
                                      + ("(goal constraints count at their stage's last step, path constraints "
                                         "at every step of their stage)" if cfg.scope_mode == "scoped" else
                                         "(every constraint at every timestep, Eq. 2 as printed)")
                                      + f" · T = {T}")
            self.program_error.visible = bool(prog.program_error)
            self.program_error.content = f"⚠ **program error:** `{_md(prog.program_error or '')}`"
            self._rebuild_rows(prog, T, cfg.scope_mode)
            self.versions.content = versions_markdown(st.trial.programs, prog)
            self.redraw_diff()
            self.redraw_plot()

    def _sync_inputs(self, prog: ConstraintProgram | None) -> None:
        """Follow the active version in the editor unless the user has a draft there."""
        src = prog.source if prog is not None else ""
        if self.editor.value == (self._synced_source or "") and src != self._synced_source:
            self.editor.value = src
            self._synced_source = src
        cfg = self.state.trial.config
        if self._synced_eps is None or float(self.eps.value) == self._synced_eps:
            self.eps.value = self._synced_eps = float(cfg.eps)
        if self._synced_lam is None or float(self.lam.value) == self._synced_lam:
            self.lam.value = self._synced_lam = float(cfg.optimize.lam)

    def _rebuild_rows(self, prog: ConstraintProgram | None, T: int, mode: str) -> None:
        names = prog.names if prog is not None else ()
        if names != self._spec_names:
            for md, cb in self._rows:
                md.remove()
                cb.remove()
            self._rows = []
            if prog is not None:
                with self.list_folder:
                    for spec in prog.constraints:
                        md = self.gui.add_markdown("")
                        cb = self.gui.add_checkbox("enabled", initial_value=spec.enabled,
                                                   hint=f"switch {spec.name} on or off")
                        cb.on_update(lambda _ev, n=spec.name, c=cb: self._toggled(n, c))
                        self._rows.append((md, cb))
            self._spec_names = names
            labels = list(names) or ["–"]
            self.plot_pick.options = labels
            if self.plot_pick.value not in labels:
                self.plot_pick.value = labels[0]
        if prog is None:
            return
        self._toggling = True
        try:
            for spec, (md, cb) in zip(prog.constraints, self._rows):
                md.content = constraint_markdown(spec, prog, T, mode)
                if cb.value != spec.enabled:
                    cb.value = spec.enabled
                cb.disabled = spec.error is not None
        finally:
            self._toggling = False

    def _toggled(self, name: str, cb) -> None:
        if not self._toggling:
            self.toggle(name, bool(cb.value))

    def redraw_selection(self) -> None:
        """The client picked another rollout: the plot follows."""
        self.redraw_plot()

    def redraw_diff(self) -> None:
        """Show the diff the dropdown asks for: against the previous, the original or the draft."""
        st = self.state
        prog = st.trial.program
        target = self.diff_pick.value
        if prog is None:
            self.diff.content = ""
            return
        if target == "previous version":
            self.diff.content = diff_markdown(parent_program(st.trial.programs, prog), prog, "previous version")
        elif target == "original VLM program":
            self.diff.content = diff_markdown(original_program(st.trial.programs), prog, "the original VLM program")
        else:
            text = unified_diff(prog.source, self.editor.value, f"v{prog.version} (active)", "editor draft")
            self.diff.content = ("**editor draft vs active v%d**\n\n" % prog.version) + (
                "```diff\n" + text + "```" if text else "_the editor holds the active version_")

    # ---- the violation plot -------------------------------------------------------------------

    def _trajectory_values(self, key: str, traj) -> tuple[np.ndarray, dict] | None:
        prog = self.state.trial.program
        if traj is None or prog is None:
            return None
        k = (prog.version, key, id(traj))
        if k not in self._traj_values:
            try:
                self._traj_values[k] = trajectory_values(self.state.trial, traj.T_world_ee)
            except Exception as e:  # a sandbox failure is shown, never raised into the GUI thread
                return np.full((len(traj.T_world_ee), len(prog.names)), np.nan), {"*": str(e)}
            if len(self._traj_values) > 16:
                self._traj_values.pop(next(iter(self._traj_values)))
        return self._traj_values[k]

    def plot_series(self) -> tuple[list[str], list[np.ndarray], str]:
        """(labels, (T,) value arrays, words) of the picked constraint's violation plot."""
        st = self.state
        prog = st.trial.program
        name = self.plot_pick.value
        if prog is None or name not in prog.names:
            return [], [], "_no constraint to plot_"
        c = prog.names.index(name)
        labels, arrays, notes = [], [], []
        i = st.selected_rollout(self.client_id)
        sel = st.output("selection")
        cost = sel.cost(i) if sel is not None and i is not None else None
        if cost is not None:
            labels.append(f"rollout {i}")
            arrays.append(np.asarray(cost.values[:, c], dtype=np.float64))
            if name in cost.errors:
                notes.append(f"rollout {i}: {_md(cost.errors[name])}")
        elif i is not None:
            notes.append(f"rollout {i} is not lifted (or selection has not run under this version)")
        retarget = st.output("retarget")
        opt = st.output("optimize")
        for label, traj in (("xi0", retarget), ("xi*", opt.trajectory if opt is not None else None)):
            got = self._trajectory_values(label, traj)
            if got is None:
                continue
            values, errors = got
            labels.append(label)
            arrays.append(values[:, c] if values.shape[1] > c else np.full(values.shape[0], np.nan))
            err = errors.get(name) or errors.get("*")
            if err:
                notes.append(f"{label}: {_md(err)}")
        T = st.n_frames()
        spec = prog.constraints[c]
        scope = scope_text(spec, prog, T, st.trial.config.scope_mode)
        words = [f"`{name}`: {scope}" + ("" if spec.enabled else " · **switched off**")]
        mask = scope_mask(prog, T, mode=st.trial.config.scope_mode)[:, c]
        for label, a in zip(labels, arrays):
            n = min(len(a), len(mask))
            bad = np.flatnonzero(mask[:n] & (a[:n] > 0))
            nan = np.flatnonzero(~np.isfinite(a))
            w = f"{label}: " + (f"violated in scope at {len(bad)} timestep(s), max {_fmt(float(np.max(a[bad])))}"
                                if len(bad) else "satisfied in scope")
            if len(nan):
                w += f"; no value (NaN) at {len(nan)} timestep(s)"
            words.append(w)
        return labels, arrays, "  \n".join(words + notes)

    def redraw_plot(self) -> None:
        """Redraw the picked constraint's violation plot along this browser's rollout."""
        with self._lock:
            labels, arrays, words = self.plot_series()
            self.plot_text.content = words
            T = max([len(a) for a in arrays] + [2])
            x = np.arange(T, dtype=np.float64)
            data = [x]
            series = [{"label": "t"}]
            for label, a in zip(labels, arrays):
                y = np.zeros(T)
                y[:len(a)] = np.nan_to_num(np.asarray(a, dtype=np.float64), nan=0.0, posinf=PLOT_CAP,
                                           neginf=-PLOT_CAP)[:T]
                data.append(np.clip(y, -PLOT_CAP, PLOT_CAP))
                color = SERIES_COLORS["rollout"] if label.startswith("rollout") else SERIES_COLORS[label]
                series.append({"label": label, "stroke": color, "width": 2})
            data.append(np.zeros(T))
            series.append({"label": "0 (satisfied below)", "stroke": SERIES_COLORS["zero"], "width": 1,
                           "dash": [4, 4]})
            if len(series) != len(self.plot.series):
                with self.plot_folder:
                    old = self.plot
                    self.plot = self.gui.add_uplot(tuple(data), tuple(series), title=old.title, aspect=1.6,
                                                   scales=X_NOT_TIME, order=old.order)
                    old.remove()
            else:
                self.plot.series = tuple(series)
                self.plot.data = tuple(data)

    def remove(self) -> None:
        """Take the tab's folders off the page."""
        for f in (self.folder, self.list_folder, self.costs_folder, self.plot_folder, self.diff_folder):
            f.remove()
