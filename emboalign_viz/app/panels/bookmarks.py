"""The bookmarks of the Annotate tab: mark a moment (rollout, frame) of the open session with a note.

"Bookmark this moment" appends (session, this browser's selected rollout, its frame, the note, its
author) to the store's SQLite file (`AnnotationStore.add_bookmark`); every browser's list then redraws
(the store tells its listeners "annotations"). Picking a bookmark and pressing "Go" sets this
browser's rollout selection and time slider to the bookmark's; a bookmark whose rollout or frame the
session does not have (any more) is refused with a message.
"""

from __future__ import annotations

import sqlite3
from typing import Callable

import viser

from emboalign_viz.app.state import AppState
from emboalign_viz.store.annotations import AnnotationError, AnnotationStore
from emboalign_viz.store.bookmarks import MAX_BOOKMARK_NOTE, Bookmark, BookmarkError

NONE = "–"
Jump = Callable[[int | None, int | None], None]  # (rollout, frame); None leaves that one as it is


def _md(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ").replace("<", "&lt;").replace(">", "&gt;")


def _dash(v: int | None) -> str:
    return "–" if v is None else str(v)


def bookmark_option(b: Bookmark) -> str:
    """A bookmark as the "Go to" dropdown shows it (unique by its row id)."""
    note = b.note.replace("\n", " ")
    note = note if len(note) <= 40 else note[:39] + "…"
    return f"#{b.id} · rollout {_dash(b.rollout)}, frame {_dash(b.frame)} · {b.author}" + (f" · {note}" if note else "")


def bookmarks_markdown(rows: list[Bookmark]) -> str:
    """Every bookmark of a session, oldest first: author, rollout, frame, note."""
    if not rows:
        return "_no bookmarks yet for this session_"
    lines = ["| # | author | rollout | frame | note |", "|---|---|---|---|---|"]
    lines += [f"| {b.id} | **{_md(b.author)}** | {_dash(b.rollout)} | {_dash(b.frame)} | {_md(b.note)[:120]} |"
              for b in rows]
    return "\n".join(lines)


def out_of_range(state: AppState, b: Bookmark) -> str | None:
    """Why the open session cannot show a bookmark's moment (None: it can)."""
    rs = state.output("rollouts")
    count = rs.count if rs is not None else 0
    if b.rollout is not None and not 0 <= b.rollout < count:
        have = f"it has rollouts 0 to {count - 1}" if count else "it has no rollouts now (run Rollouts first)"
        return f"bookmark #{b.id}: rollout {b.rollout} is not in this session ({have})"
    n = state.n_frames()
    if b.frame is not None and not 0 <= b.frame < n:
        return f"bookmark #{b.id}: frame {b.frame} is not in this session (it has frames 0 to {n - 1})"
    return None


class BookmarksPanel:
    """The "Bookmarks" folder of one client's Annotate tab.

    Args:
        gui: the GUI API to build in.
        state: the app store (its session's store root holds annotations.sqlite).
        client_id: whose rollout and frame a bookmark marks, and whose view "Go" moves.
        author: returns this browser's author (the Annotate tab's Author field).
        say: shows a message to this client (in the tab and as a notification).
        jump: sets this browser's rollout selection and time slider (None: "Go" only says where).
        order: where the folder goes in the tab.
    """

    def __init__(self, gui: viser.GuiApi, state: AppState, client_id: int, author: Callable[[], str],
                 say: Callable[[str], None], jump: Jump | None = None, order: float = 40.5) -> None:
        self.state = state
        self.client_id = client_id
        self._author = author
        self._say_to_user = say
        self._jump = jump
        self.session = state.session
        self.store = AnnotationStore(self.session.path.parent) if self.session is not None else None
        self._by_option: dict[str, Bookmark] = {}
        self.folder = gui.add_folder("Bookmarks", order=order)
        with self.folder:
            self.moment = gui.add_markdown("")
            self.note = gui.add_text("Bookmark note", "", hint=f"what to look at here (at most {MAX_BOOKMARK_NOTE} "
                                                               "characters); the author is the Author above")
            self.add_button = gui.add_button("Bookmark this moment", icon=viser.Icon.BOOKMARK_PLUS)
            self.table = gui.add_markdown("")
            self.pick = gui.add_dropdown("Go to bookmark", [NONE], initial_value=NONE)
            self.go_button = gui.add_button("Go", icon=viser.Icon.ARROW_RIGHT, disabled=True)
            self.message = gui.add_markdown("")
        self.add_button.on_click(lambda _: self.add())
        self.pick.on_update(lambda _: self._picked())
        self.go_button.on_click(lambda _: self.go())

    def moment_now(self) -> tuple[int | None, int]:
        """The rollout selected and the frame shown in this browser: what a bookmark made now marks."""
        return self.state.selected_rollout(self.client_id), int(self.state.client(self.client_id).frame)

    # ---- actions -------------------------------------------------------------------------------

    def add(self) -> int | None:
        """Bookmark this browser's moment in the SQLite store; returns the row id (None when refused)."""
        if self.store is None:
            self._say("this session is not stored, so it cannot be bookmarked")
            return None
        rollout, frame = self.moment_now()
        rec = self.session.latest_record("constraints", "done")
        try:
            row = self.store.add_bookmark(Bookmark(
                session_id=self.session.session_id, author=self._author(), rollout=rollout, frame=frame,
                note=self.note.value, constraint_version=rec.version if rec is not None else None))
        except (BookmarkError, AnnotationError, OSError, sqlite3.Error) as e:
            self._say(str(e) + ("; type your name as Author above" if getattr(e, "field", "") == "author" else ""))
            return None
        self.note.value = ""
        self.message.content = f"bookmarked rollout {_dash(rollout)}, frame {frame} as #{row}"
        self.state.changed("annotations")  # every browser's list redraws
        return row

    def go(self, bookmark_id: int | None = None) -> bool:
        """Move this browser to a bookmark's rollout and frame (the one picked, or ``bookmark_id``).

        Returns whether it moved; a bookmark the session cannot show gets a message instead.
        """
        if bookmark_id is None:
            b = self._by_option.get(self.pick.value)
        else:
            b = next((x for x in self._by_option.values() if x.id == bookmark_id), None)
        if b is None:
            self._say("pick a bookmark first" if bookmark_id is None else f"no bookmark #{bookmark_id} in this session")
            return False
        why = out_of_range(self.state, b)
        if why is not None:
            self._say(why)
            return False
        if self._jump is None:
            self.message.content = f"bookmark #{b.id}: rollout {_dash(b.rollout)}, frame {_dash(b.frame)}"
            return False
        try:
            self._jump(b.rollout, b.frame)
        except Exception as e:  # a redraw failing must not take the server's callback thread with it
            self._say(f"bookmark #{b.id}: could not move there ({type(e).__name__}: {e})")
            return False
        self.message.content = f"at bookmark #{b.id}: rollout {_dash(b.rollout)}, frame {_dash(b.frame)}"
        return True

    def _picked(self) -> None:
        self.go_button.disabled = self.pick.value not in self._by_option

    def _say(self, text: str) -> None:
        self.message.content = f"_{_md(text)}_"
        self._say_to_user(text)

    # ---- redraw --------------------------------------------------------------------------------

    def follow_view(self) -> None:
        """Show which moment "Bookmark this moment" marks (this browser's rollout and frame)."""
        rollout, frame = self.moment_now()
        self.moment.content = f"This moment: rollout **{_dash(rollout)}**, frame **{frame}**"

    def update(self) -> None:
        """Redraw the session's bookmarks from the store."""
        if self.store is None:
            self.table.content = "_this session is not stored: bookmarks need a session in a store_"
            self.add_button.disabled = self.go_button.disabled = True
            return
        try:
            rows = self.store.bookmarks(self.session.session_id)
        except (AnnotationError, OSError, sqlite3.Error) as e:
            self.table.content = f"_cannot read the bookmarks: {_md(str(e))}_"
            return
        self.table.content = bookmarks_markdown(rows)
        self._by_option = {bookmark_option(b): b for b in rows}
        chosen = self.pick.value
        options = [NONE] + list(self._by_option)
        self.pick.options = options
        self.pick.value = chosen if chosen in options else NONE
        self._picked()
        self.follow_view()

    def remove(self) -> None:
        """Take the folder off the page."""
        self.folder.remove()
