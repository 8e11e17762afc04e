"""The stage bar: every stage with its state and backend, and the buttons that drive the pipeline."""

from __future__ import annotations

from typing import Callable

import viser

from emboalign_viz.app.state import AppState, StageRow
from pipeline.core.types import STAGE_TITLES, STAGES

# How each state reads in the bar (an icon that survives a monochrome screenshot, and the word).
STATE_LABELS: dict[str, str] = {
    "not-run": "○ not run",
    "running": "▶ running",
    "done": "✓ done",
    "reused": "↺ reused",
    "stale": "⚠ stale",
    "failed": "✗ failed",
    "skipped": "– skipped",
    "cancelled": "■ cancelled",
    "needs-input": "✋ needs input",
}


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ").replace("<", "&lt;").replace(">", "&gt;")


def row_markdown(row: StageRow) -> str:
    """One table row: stage, state (with progress), backend, note or error."""
    state = STATE_LABELS.get(row.state, row.state)
    if row.state == "running" and row.progress is not None:
        state += f" {row.progress * 100:.0f}%"
    detail = row.error or (row.progress_text if row.state == "running" else row.note)
    if row.state == "failed" and row.error:
        detail = f"**{_md_escape(row.error)[:240]}**"
    elif row.state == "needs-input":  # the whole sentence: it says what to do
        detail = f"**{_md_escape(row.note or '')[:400]}**"
    else:
        detail = _md_escape(detail or "")
        if len(detail) > 70:
            detail = detail[:68] + "…"
    backend = _md_escape(row.backend) if row.backend else ""
    return f"| {row.title} | {state} | `{backend}` | {detail} |" if backend else \
        f"| {row.title} | {state} | | {detail} |"


def stages_markdown(rows: list[StageRow]) -> str:
    """The stage bar as a markdown table, one row per stage."""
    lines = ["| stage | state | backend | note |", "|---|---|---|---|"]
    lines += [row_markdown(r) for r in rows]
    return "\n".join(lines)


class StageBar:
    """The "Pipeline" folder of one client: the stage table, progress, and the drive buttons.

    Args:
        gui: the GUI API to build in (a client's, or the server's in tests).
        state: the app store.
        notify: shows a short message to this client (errors, "busy").
    """

    def __init__(self, gui: viser.GuiApi, state: AppState, notify: Callable[[str], None]) -> None:
        self.state = state
        self._notify_user = notify
        self.folder = gui.add_folder("Pipeline", order=10)
        with self.folder:
            self.table = gui.add_markdown("")
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.progress_text = gui.add_markdown("", visible=False)
            self.next_button = gui.add_button("Next step", icon=viser.Icon.PLAYER_TRACK_NEXT, color="blue")
            self.all_button = gui.add_button("Run all", icon=viser.Icon.PLAYER_SKIP_FORWARD)
            self.stage_pick = gui.add_dropdown("Stage", [STAGE_TITLES[s] for s in STAGES],
                                               initial_value=STAGE_TITLES[STAGES[0]])
            self.rerun_button = gui.add_button("Re-run from here", icon=viser.Icon.REFRESH)
            self.cancel_button = gui.add_button("Cancel", icon=viser.Icon.PLAYER_STOP, color="red",
                                                disabled=True)
            self.message = gui.add_markdown("")
        self.next_button.on_click(lambda _: self._submit("next"))
        self.all_button.on_click(lambda _: self._submit("all"))
        self.rerun_button.on_click(lambda _: self._submit("rerun_from", self.picked_stage))
        self.cancel_button.on_click(lambda _: self._cancel())
        self.update()

    @property
    def picked_stage(self) -> str:
        """The stage whose title is picked in the dropdown."""
        title = self.stage_pick.value
        return next(s for s in STAGES if STAGE_TITLES[s] == title)

    def _submit(self, job: str, stage: str | None = None) -> None:
        ok, msg = self.state.submit(job, stage)
        self.message.content = "" if ok else f"_{msg}_"
        if not ok:
            self._notify_user(msg)
        self.update()

    def _cancel(self) -> None:
        if self.state.cancel():
            self.message.content = "_cancelling: the stage stops at its next check_"

    def update(self, kind: str = "stages") -> None:
        """Redraw from the store."""
        rows = self.state.rows()
        busy = self.state.busy
        self.table.content = stages_markdown(rows)
        running = next((r for r in rows if r.state == "running"), None)
        self.progress.visible = busy
        self.progress_text.visible = busy
        if running is not None:
            self.progress.value = float(running.progress or 0.0) * 100.0
            self.progress_text.content = f"**{running.title}**: {_md_escape(running.progress_text)}"
        elif busy:
            self.progress.value = 0.0
            self.progress_text.content = "_starting..._"
        all_up_to_date = self.state.trial.next_stage() is None
        self.next_button.disabled = busy or all_up_to_date
        self.all_button.disabled = busy or all_up_to_date
        self.rerun_button.disabled = busy
        self.cancel_button.disabled = not busy
        if not busy and self.state.last_error:
            self.message.content = f"_error: {_md_escape(self.state.last_error)}_"

    def remove(self) -> None:
        """Take the stage bar off the page."""
        self.folder.remove()


