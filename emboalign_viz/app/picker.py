"""The session picker of `emboalign-viz app` and `demo`: a "Sessions" folder to open a stored session, start
a demo, or open one of the failure-mode examples."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Protocol

import viser

from emboalign_viz.app.opening import demo_state, open_state
from emboalign_viz.app.state import AppState
from emboalign_viz.examples import EXAMPLES
from pipeline.core.config import TASKS


class StateHost(Protocol):
    """What the picker opens a session in (the app: every browser switches to the new state)."""

    def open_state(self, state: AppState) -> None:
        """Close the open session and show `state` in every browser."""


class SessionPicker:
    """The "Sessions" folder: pick a stored session or start a new demo session.

    Args:
        server: the viser server whose shared GUI gets the folder.
        store_fn: returns the `SessionStore` to list (asked again on every refresh).
        app: where a picked or new session is opened.
    """

    def __init__(self, server: viser.ViserServer, store_fn: Callable[[], object], app: StateHost) -> None:
        self.server = server
        self.store_fn = store_fn
        self.app = app
        gui = server.gui
        self._ids: dict[str, Path] = {}
        with gui.add_folder("Sessions", order=0):
            self.info = gui.add_markdown("")
            self.pick = gui.add_dropdown("Session", ["–"], initial_value="–")
            self.open_button = gui.add_button("Open", icon=viser.Icon.FOLDER_OPEN)
            self.refresh_button = gui.add_button("Refresh list", icon=viser.Icon.REFRESH)
            self.task = gui.add_dropdown("Task", list(TASKS), initial_value="stack")
            self.seed = gui.add_number("Seed", 0, step=1)
            self.new_button = gui.add_button("New demo session", icon=viser.Icon.PLUS)
            examples = [ex.label for ex in EXAMPLES] or ["–"]
            self.example = gui.add_dropdown("Failure-mode example", examples, initial_value=examples[0])
            self.example_button = gui.add_button("Open example", icon=viser.Icon.BUG, disabled=not EXAMPLES)
        self.open_button.on_click(lambda _: self.open_selected())
        self.example_button.on_click(lambda _: self.open_example())
        self.refresh_button.on_click(lambda _: self.refresh())
        self.new_button.on_click(lambda _: self.new_demo())
        self.refresh()

    def refresh(self) -> None:
        """List the store's sessions again (a ✓ / ✗ marks a session's verdict)."""
        store = self.store_fn()
        rows = store.list()
        self._ids = {}
        for r in rows:
            flag = "" if r.success is None else (" ✓" if r.success else " ✗")
            self._ids[f"{r.session_id}{flag}"] = Path(r.path)
        labels = list(self._ids) or ["–"]
        self.pick.options = labels
        self.pick.value = labels[0]
        self.info.content = f"{len(rows)} session(s) in `{store.root}`"

    def open_selected(self) -> bool:
        """Open the picked session in the app; False (and a message) if there is none or it is unreadable."""
        path = self._ids.get(self.pick.value)
        if path is None:
            self.info.content = "_no session to open: start a new demo session_"
            return False
        try:
            state = open_state(path)
        except Exception as e:  # a corrupt session is reported, the app goes on
            self.info.content = f"_cannot open {path.name}: {e}_"
            return False
        self.app.open_state(state)
        self.info.content = f"opened `{path.name}`"
        return True

    def open_example(self) -> bool:
        """Start the picked failure-mode example (`emboalign_viz.examples`) as a new session and open it."""
        ex = next((e for e in EXAMPLES if e.label == self.example.value), None)
        if ex is None:
            self.info.content = "_no failure-mode example picked_"
            return False
        store = self.store_fn()
        state = demo_state(config=ex.config(), store=store.root)
        self.app.open_state(state)
        self.refresh()
        self.info.content = f"example `{state.session.session_id}`: {ex.shows}"
        return True

    def new_demo(self) -> None:
        """Start a new demo session of the chosen task and seed in the store and open it."""
        store = self.store_fn()
        state = demo_state(self.task.value, int(self.seed.value), store.root)
        self.app.open_state(state)
        self.refresh()
        self.info.content = f"new session `{state.session.session_id}`"
