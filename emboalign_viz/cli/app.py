"""What `emboalign-viz demo | open | app` call: build the store, start the server, print the URL.

Each command function blocks until Ctrl-C unless `block=False` (tests), and returns the `App`.
"""

from __future__ import annotations

import socket
import sys
import threading
import warnings
from pathlib import Path
from typing import Callable, TextIO

import viser

from pipeline.core.config import TASKS, PipelineConfig
from pipeline.graph.trial import Trial

from emboalign_viz.app.server import App, serve
from emboalign_viz.app.state import AppState, trial_from_session
from emboalign_viz.runner import resolve_store

LOCALHOST = "127.0.0.1"
DEFAULT_PORT = 8080


class PortBusy(Exception):
    """The requested port is taken (viser would silently move to the next one)."""


def check_port(host: str, port: int) -> None:
    """Raise PortBusy if `port` cannot be bound on `host` (port 0 means any free port)."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as e:
            raise PortBusy(f"port {port} on {host} is busy ({e.strerror}); pass --port with a free port, "
                           f"or --port 0 for any free one") from None


def start_server(host: str = LOCALHOST, port: int = DEFAULT_PORT, *, out: TextIO | None = None
                 ) -> tuple[viser.ViserServer, str]:
    """Check the port, warn about a non-local bind, start viser; returns (server, url)."""
    out = out or sys.stdout
    check_port(host, port)
    if host not in (LOCALHOST, "localhost", "::1"):
        msg = (f"binding {host}:{port}: anyone who can reach this port can use the app "
               f"(run stages, edit constraints, read the session)")
        warnings.warn(msg, stacklevel=2)
        out.write(f"warning: {msg}\n")
    server = viser.ViserServer(host=host, port=port, verbose=False)
    real = server.get_port()
    if port != 0 and real != port:
        server.stop()
        raise PortBusy(f"port {port} on {host} became busy while starting (viser picked {real}); try again")
    shown = LOCALHOST if host in ("0.0.0.0", "::") else host
    url = f"http://{shown}:{real}"
    return server, url


def dispatch_token_for(host: str, out: TextIO | None = None) -> str | None:
    """A dispatch token when the app is reachable beyond loopback (printed here, typed in the Robot tab)."""
    if host in (LOCALHOST, "localhost", "::1"):
        return None
    from emboalign_viz.app.robot_link import new_token

    token = new_token()
    (out or sys.stdout).write(f"robot dispatch token: {token} (the Robot tab asks for it before sending)\n")
    return token


def _wait_forever(app: App) -> None:
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.close()


def demo_state(task: str = "stack", seed: int = 0, store: Path | None = None,
               config: PipelineConfig | None = None) -> AppState:
    """A fresh session on the embedded tabletop with the observation loaded, later stages pending."""
    from emboalign_viz.store.sessions import SessionStore
    from pipeline.sim import make_world

    cfg = config or PipelineConfig(task=task, seed=seed)
    cfg.validate()
    store_obj = SessionStore(resolve_store(store))
    store_obj.ensure_writable()
    world = make_world(cfg.task, cfg.seed, cfg.width, cfg.height)
    session = store_obj.create(cfg, world.instruction, task=cfg.task)
    session.save_eval_only("world", world.to_dict())
    trial = Trial(cfg, world=world)
    state = AppState(trial, session, recording="primary")
    state.submit("stage", "observation")
    state.wait_idle(60)
    return state


def open_state(path: Path | str) -> AppState:
    """The store of a stored session: done stages loaded, the rest not run."""
    from emboalign_viz.store.sessions import Session

    session = Session.load(Path(path))
    trial = trial_from_session(session)
    mode = "extra" if (session.path / "recording.rrd").exists() else "primary"
    return AppState(trial, session, recording=mode)


def demo(task: str = "stack", seed: int = 0, host: str = LOCALHOST, port: int = DEFAULT_PORT,
         store: Path | None = None, *, block: bool = True, out: TextIO | None = None) -> App:
    """`emboalign-viz demo`: a fresh session on the embedded tabletop, served."""
    out = out or sys.stdout
    if task not in TASKS:
        raise ValueError(f"--task: unknown task {task!r}; expected one of {', '.join(TASKS)}")
    server, url = start_server(host, port, out=out)
    try:
        state = demo_state(task, seed, store)
    except BaseException:
        server.stop()
        raise
    app = serve(state, server, url=url, dispatch_token=dispatch_token_for(host, out))
    out.write(f"session {state.session.path}\nopen {url}\n")
    out.flush()
    if block:
        _wait_forever(app)
    return app


def open_session(path: Path | str, host: str = LOCALHOST, port: int = DEFAULT_PORT, *,
                 rollout: int | None = None, frame: int | None = None, block: bool = True,
                 out: TextIO | None = None) -> App:
    """`emboalign-viz open SESSION_DIR`: serve a stored session (stages that never ran show as not run)."""
    out = out or sys.stdout
    state = open_state(path)
    try:
        server, url = start_server(host, port, out=out)
    except BaseException:
        state.close()
        raise
    app = serve(state, server, url=url, initial_rollout=rollout, initial_frame=frame,
                dispatch_token=dispatch_token_for(host, out))
    out.write(f"session {state.session.path}\nopen {url}\n")
    out.flush()
    if block:
        _wait_forever(app)
    return app


def app(store: Path | None = None, host: str = LOCALHOST, port: int = DEFAULT_PORT, *, block: bool = True,
        out: TextIO | None = None) -> App:
    """`emboalign-viz app`: a session picker over the store; a picked session opens in place."""
    from emboalign_viz.store.sessions import SessionStore

    out = out or sys.stdout
    root = resolve_store(store)
    server, url = start_server(host, port, out=out)
    application = serve(None, server, url=url, picker=lambda: SessionStore(root),
                        dispatch_token=dispatch_token_for(host, out))
    out.write(f"store {root}\nopen {url}\n")
    out.flush()
    if block:
        _wait_forever(application)
    return application


class SessionPicker:
    """The "Sessions" folder: pick a stored session or start a new demo session."""

    def __init__(self, server: viser.ViserServer, store_fn: Callable[[], object], app: App) -> None:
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
        self.open_button.on_click(lambda _: self.open_selected())
        self.refresh_button.on_click(lambda _: self.refresh())
        self.new_button.on_click(lambda _: self.new_demo())
        self.refresh()

    def refresh(self) -> None:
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

    def new_demo(self) -> None:
        store = self.store_fn()
        state = demo_state(self.task.value, int(self.seed.value), store.root)
        self.app.open_state(state)
        self.refresh()
        self.info.content = f"new session `{state.session.session_id}`"
