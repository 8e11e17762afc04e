"""The annotate panel: label the open session's outcome and failure mode, side by side with others.

A label (outcome, one of the paper's five failure modes, the rollout and frame concerned, a note, an
author) goes into the store's SQLite file (`AnnotationStore`) at once; every browser's panel then
redraws (the store tells its listeners "annotations" and each view redraws its panel), and a reload
reads it back. The author is kept
per browser; the rollout and frame follow this browser's selection and time slider unless unticked.
A label made against an older constraint version or other parameters is marked as such. The tab's
bookmarks (a moment marked with a note, and "Go" back to it) are `BookmarksPanel` (``bookmarks.py``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import viser

from emboalign_viz.app.opening import open_state
from emboalign_viz.app.panels.bookmarks import BookmarksPanel, Jump
from emboalign_viz.app.panels.suggestion import SuggestionBox
from emboalign_viz.app.state import AppState
from emboalign_viz.store import SessionStore
from emboalign_viz.store.annotations import (
    FAILURE_MODE_LABELS,
    FAILURE_MODES,
    OUTCOMES,
    Annotation,
    AnnotationError,
    AnnotationStore,
)

NONE = "–"
NO_MODE = "– (not known)"
VERDICT_SOURCE_LABELS = {"kinematic-sim": "kinematic sim", "simulated-controller": "simulated controller",
                         "real-robot": "real robot", "human": "human"}


def _md(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ").replace("<", "&lt;").replace(">", "&gt;")


def label_context(state: AppState) -> tuple[int | None, dict]:
    """What a new label is made against: (newest done constraints version in the session, parameters now)."""
    rec = state.session.latest_record("constraints", "done") if state.session is not None else None
    return (rec.version if rec is not None else None), state.trial.config.to_dict()


def labels_markdown(current: dict[str, Annotation], version: int | None, params: dict) -> str:
    """The current label of each author, one row each, marking labels made against something older."""
    if not current:
        return "_no labels yet for this session_"
    lines = ["| author | outcome | failure mode | rollout | frame | note | made against |", "|---|---|---|---|---|---|---|"]
    for author in sorted(current, key=str.lower):
        a = current[author]
        against = f"constraints v{a.constraint_version}" if a.constraint_version is not None else "no constraints"
        if AnnotationStore.is_outdated(a, version, params):
            why = (f"older constraints (now v{version})" if a.constraint_version != version
                   else "other parameters")
            against = f"⚠ {against}: {why}"
        mode = FAILURE_MODE_LABELS.get(a.failure_mode, "–") if a.failure_mode else "–"
        lines.append(f"| **{_md(a.author)}** | {a.outcome} | {mode} | {'–' if a.rollout is None else a.rollout} | "
                     f"{'–' if a.frame is None else a.frame} | {_md(a.note)[:80]} | {against} |")
    return "\n".join(lines)


def verdicts_markdown(machine: list[dict], current: dict[str, Annotation]) -> str:
    """Every verdict of the trial with its source; a human label counts over a machine verdict."""
    rows = [(VERDICT_SOURCE_LABELS.get(v.get("source", ""), v.get("source", "?")),
             "success" if v.get("success") else "failure", v.get("reason", ""), v.get("recorded", ""))
            for v in machine]
    rows += [(f"human ({a.author})", a.outcome, FAILURE_MODE_LABELS.get(a.failure_mode, "") if a.failure_mode else "",
              a.created or "") for a in current.values()]
    if not rows:
        return "_no verdict yet: run **Execute**, or save a label_"
    if current:
        votes = [a.outcome for a in current.values()]
        n_ok = votes.count("success")
        n_bad = len(votes) - n_ok
        overall = ("success" if n_ok > n_bad else "failure" if n_bad > n_ok else "tied") + \
            f" (human, majority of {len(votes)})"
    else:
        overall = f"{rows[len(machine) - 1][1]} ({rows[len(machine) - 1][0]}, latest)"
    lines = [f"**Verdict: {overall}**", "", "| source | outcome | reason | when |", "|---|---|---|---|"]
    lines += [f"| {s} | {o} | {_md(r)[:90]} | {w[:19]} |" for s, o, r, w in rows]
    return "\n".join(lines)


def open_in_app(app, path: Path) -> None:
    """Open a stored session in the running app (every browser switches to it)."""
    app.open_state(open_state(path))


class AnnotatePanel:
    """The "Annotate" tab of one client.

    Args:
        gui: the GUI API to build in.
        state: the app store (its session's store root holds annotations.sqlite).
        client_id: whose rollout and frame a label concerns by default.
        notify: shows a short message to this client.
        open_session: opens another session of the store in the app (None: "Next unannotated" only names it).
        jump: sets this browser's rollout selection and time slider, for a bookmark's "Go" (None: it only
            says where the bookmark is).
    """

    def __init__(self, gui: viser.GuiApi, state: AppState, client_id: int, notify: Callable[[str], None],
                 open_session: Callable[[Path], None] | None = None, jump: Jump | None = None) -> None:
        self.state = state
        self.client_id = client_id
        self._notify_user = notify
        self._open_session = open_session
        self.session = state.session
        self.store = AnnotationStore(self.session.path.parent) if self.session is not None else None
        self._updating = False
        self.folder = gui.add_folder("Label this trial", order=40)
        with self.folder:
            self.header = gui.add_markdown("")
            self.suggestion = SuggestionBox(gui, state)
            self.author = gui.add_text("Author", "", hint="your name; kept for this browser")
            self.outcome = gui.add_dropdown("Outcome", OUTCOMES, initial_value="failure")
            self.mode = gui.add_dropdown("Failure mode", [NO_MODE] + [FAILURE_MODE_LABELS[m] for m in FAILURE_MODES],
                                         initial_value=NO_MODE)
            self.follow = gui.add_checkbox("Concerns my rollout & frame", True,
                                           hint="the rollout selected and the frame shown in this browser")
            self.rollout = gui.add_number("Rollout (-1: none)", -1, min=-1, step=1, disabled=True)
            self.frame = gui.add_number("Frame", 0, min=0, step=1, disabled=True)
            self.note = gui.add_text("Note", "", multiline=True)
            self.note_pick = gui.add_dropdown("Earlier notes", [NONE], initial_value=NONE)
            self.save_button = gui.add_button("Save label", icon=viser.Icon.DEVICE_FLOPPY, color="green")
            self.message = gui.add_markdown("")
        self.bookmarks = BookmarksPanel(gui, state, client_id, author=lambda: self.author.value, say=notify,
                                        jump=jump, order=40.5)
        self.labels_folder = gui.add_folder("Labels (current, per author)", order=41)
        with self.labels_folder:
            self.table = gui.add_markdown("")
            self.history = gui.add_markdown("")
        self.verdicts_folder = gui.add_folder("Verdicts", order=42)
        with self.verdicts_folder:
            self.verdicts = gui.add_markdown("")
        self.next_folder = gui.add_folder("Next trial", order=43)
        with self.next_folder:
            self.only_mine = gui.add_checkbox("Unlabelled by me", False,
                                              hint="skip only the sessions this author labelled")
            self.next_button = gui.add_button("Next unannotated", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.next_text = gui.add_markdown("")
        self.outcome.on_update(lambda _: self._outcome_changed())
        self.follow.on_update(lambda _: self._follow_changed())
        self.note_pick.on_update(lambda _: self._note_picked())
        self.author.on_update(lambda _: self._refresh_suggestions())
        self.save_button.on_click(lambda _: self.save())
        self.next_button.on_click(lambda _: self.next_unannotated())

    # ---- actions -------------------------------------------------------------------------------

    def concerned(self) -> tuple[int | None, int | None]:
        """The rollout and frame a label saved now is about."""
        if self.follow.value:
            return self.state.selected_rollout(self.client_id), int(self.state.client(self.client_id).frame)
        r, f = int(self.rollout.value), int(self.frame.value)
        return (None if r < 0 else r), f

    def save(self) -> int | None:
        """Append this browser's label to the SQLite store; returns its row id (None on a bad field)."""
        if self.store is None:
            self._say("this session is not stored, so it cannot be labelled")
            return None
        outcome = self.outcome.value
        mode = None
        if outcome == "failure" and self.mode.value != NO_MODE:
            mode = next(m for m in FAILURE_MODES if FAILURE_MODE_LABELS[m] == self.mode.value)
        rollout, frame = self.concerned()
        version, params = label_context(self.state)
        try:
            row = self.store.add(Annotation(
                session_id=self.session.session_id, author=self.author.value, outcome=outcome, failure_mode=mode,
                rollout=rollout, frame=frame, note=self.note.value, constraint_version=version, params=params))
        except AnnotationError as e:
            self._say(str(e))
            return None
        self.message.content = f"saved label #{row} by **{_md(self.author.value.strip())}**"
        self.state.changed("annotations")  # every browser's panel redraws
        return row

    def next_unannotated(self) -> str | None:
        """Open the next session of the store without a label; returns its id (None: all labelled)."""
        if self.store is None:
            self._say("this session is not stored, so there is no store to look in")
            return None
        rows = SessionStore(self.store.root).list()
        author = self.author.value.strip() if self.only_mine.value else None
        if self.only_mine.value and not author:
            self._say("type your name as Author to skip only your own labels")
            return None
        sid = self.store.next_unannotated([r.session_id for r in rows], after=self.session.session_id,
                                          author=author)
        if sid is None:
            self.next_text.content = "✓ every other session in the store has a label" + (f" by {author}" if author else "")
            return None
        path = next(r.path for r in rows if r.session_id == sid)
        if self._open_session is None:
            self.next_text.content = f"next unannotated: `{sid}`"
            return sid
        self._open_session(Path(path))  # rebuilds every browser's panels, this one included
        return sid

    def _say(self, text: str) -> None:
        self.message.content = f"_{_md(text)}_"
        self._notify_user(text)

    # ---- callbacks -----------------------------------------------------------------------------

    def _outcome_changed(self) -> None:
        self.mode.disabled = self.outcome.value != "failure"

    def _follow_changed(self) -> None:
        self.rollout.disabled = self.frame.disabled = bool(self.follow.value)
        self.follow_view()

    def _note_picked(self) -> None:
        if self._updating or self.note_pick.value == NONE:
            return
        self.note.value = self.note_pick.value

    # ---- redraw --------------------------------------------------------------------------------

    def follow_view(self, frame_only: bool = False) -> None:
        """Show this browser's rollout and frame in the inputs while "Concerns my rollout & frame" is on.

        With `frame_only` (the time slider moved, up to 30 times a second) only the frame is redrawn.
        The bookmarks' "This moment" line follows either way.
        """
        self.bookmarks.follow_view()
        if not self.follow.value:
            return
        self.frame.value = int(self.state.client(self.client_id).frame)
        if not frame_only:
            r = self.state.selected_rollout(self.client_id)
            self.rollout.value = -1 if r is None else int(r)

    def update(self) -> None:
        """Redraw the labels, suggestions and verdicts from the store."""
        if self.store is None:
            self.header.content = "_this session is not stored: labels need a session in a store_"
            for h in (self.save_button, self.next_button):
                h.disabled = True
            self.bookmarks.update()
            return
        version, params = label_context(self.state)
        self.header.content = (f"Session **{self.session.session_id}** · labels go to `{self.store.path}` · "
                               f"constraints now v{version if version is not None else '–'}")
        current = self.store.current(self.session.session_id)
        self.table.content = labels_markdown(current, version, params)
        n = len(self.store.history(self.session.session_id))
        self.history.content = f"{n} label(s) in the history of this session (earlier ones are kept)." if n else ""
        self.verdicts.content = verdicts_markdown(list(self.session.manifest.get("verdicts", [])), current)
        self.bookmarks.update()
        self._refresh_suggestions()
        self._prefill(current)
        self.follow_view()

    def _prefill(self, current) -> None:
        """Pre-fill the failure mode with the machine suggestion while this author has no label of their own."""
        tri = self.suggestion.update()
        author = self.author.value.strip()
        if tri is None or tri.mode is None or (author and author in current):
            return
        label = FAILURE_MODE_LABELS[tri.mode]
        if self.mode.value == NO_MODE and label in self.mode.options:
            self.outcome.value = "failure"
            self.mode.value = label
            self.mode.disabled = False
            self.message.content = "_failure mode pre-filled from the machine suggestion: change it if you disagree_"

    def _refresh_suggestions(self) -> None:
        if self.store is None:
            return
        author = self.author.value.strip() or None
        sug = self.store.suggestions(author)
        if author and not sug["notes"]:
            sug = {**self.store.suggestions(None), "failure_modes": sug["failure_modes"]}
        self._updating = True
        try:
            chosen = self.mode.value
            self.mode.options = [NO_MODE] + [FAILURE_MODE_LABELS[m] for m in sug["failure_modes"]]
            if chosen in self.mode.options:
                self.mode.value = chosen
            self.note_pick.options = [NONE] + [n for n in sug["notes"] if n]
            self.note_pick.value = NONE
        finally:
            self._updating = False

    def remove(self) -> None:
        """Take the tab's folders off the page."""
        self.bookmarks.remove()
        for f in (self.folder, self.labels_folder, self.verdicts_folder, self.next_folder):
            f.remove()
