"""What `emboalign-viz demo | open | app` call: start the server, build the store, print the URL.

Each command function blocks until Ctrl-C unless `block=False` (tests), and returns the `App`. The
Scene setup tab reads files only from under the session store and the `data_roots` (`--data-root`),
and segments with SAM when `sam_checkpoint` (`--sam-checkpoint`, else $EMBOALIGN_SAM_CHECKPOINT) is set.
"""

from __future__ import annotations

import os
import socket
import sys
import threading
import warnings
from pathlib import Path
from typing import Sequence, TextIO

import viser

from emboalign_viz.app.opening import demo_state, open_state
from emboalign_viz.app.robot_link import new_token
from emboalign_viz.app.server import App, serve
from emboalign_viz.app.setup_actions import SetupOptions
from emboalign_viz.examples import example as failure_example
from emboalign_viz.runner import resolve_store
from emboalign_viz.store import SessionStore
from pipeline.core.config import TASKS

LOCALHOST = "127.0.0.1"
DEFAULT_PORT = 8080


class PortBusy(Exception):
    """The requested port is taken (viser would silently move to the next one)."""


def check_port(host: str, port: int) -> None:
    """Raise PortBusy if `port` cannot be bound on `host` (port 0 means any free port).

    The probe binds as the server will (asyncio's `create_server`, under viser, sets SO_REUSEADDR on
    POSIX): a port that holds only TIME-WAIT sockets from a server that just stopped is free to reuse,
    while a port another process listens on is still refused.
    """
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        if os.name == "posix":  # on Windows SO_REUSEADDR would let two servers share a port
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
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


def demo(task: str = "stack", seed: int = 0, host: str = LOCALHOST, port: int = DEFAULT_PORT,
         store: Path | None = None, *, block: bool = True, out: TextIO | None = None,
         example: str | None = None, data_roots: Sequence[Path] = (), sam_checkpoint: str | None = None) -> App:
    """`emboalign-viz demo`: a fresh session on the embedded tabletop (or the failure-mode `example`),
    served with the "Sessions" folder, from which the other failure-mode examples open in one click."""
    out = out or sys.stdout
    if task not in TASKS:
        raise ValueError(f"--task: unknown task {task!r}; expected one of {', '.join(TASKS)}")
    config = None if example is None else failure_example(example).config()
    root = resolve_store(store)
    server, url = start_server(host, port, out=out)
    try:
        state = demo_state(task, seed, root, config=config)
    except BaseException:
        server.stop()
        raise
    app = serve(state, server, url=url, picker=lambda: SessionStore(root),
                dispatch_token=dispatch_token_for(host, out),
                setup=SetupOptions.build(data_roots, sam_checkpoint, host=host))
    out.write(f"session {state.session.path}\nopen {url}\n")
    out.flush()
    if block:
        _wait_forever(app)
    return app


def open_session(path: Path | str, host: str = LOCALHOST, port: int = DEFAULT_PORT, *,
                 rollout: int | None = None, frame: int | None = None, block: bool = True,
                 out: TextIO | None = None, data_roots: Sequence[Path] = (), sam_checkpoint: str | None = None) -> App:
    """`emboalign-viz open SESSION_DIR`: serve a stored session (stages that never ran show as not run)."""
    out = out or sys.stdout
    state = open_state(path)
    try:
        server, url = start_server(host, port, out=out)
    except BaseException:
        state.close()
        raise
    app = serve(state, server, url=url, initial_rollout=rollout, initial_frame=frame,
                dispatch_token=dispatch_token_for(host, out),
                setup=SetupOptions.build(data_roots, sam_checkpoint, host=host))
    out.write(f"session {state.session.path}\nopen {url}\n")
    out.flush()
    if block:
        _wait_forever(app)
    return app


def app(store: Path | None = None, host: str = LOCALHOST, port: int = DEFAULT_PORT, *, block: bool = True,
        out: TextIO | None = None, data_roots: Sequence[Path] = (), sam_checkpoint: str | None = None) -> App:
    """`emboalign-viz app`: a session picker over the store; a picked session opens in place."""
    out = out or sys.stdout
    root = resolve_store(store)
    server, url = start_server(host, port, out=out)
    application = serve(None, server, url=url, picker=lambda: SessionStore(root),
                        dispatch_token=dispatch_token_for(host, out),
                        setup=SetupOptions.build(data_roots, sam_checkpoint, host=host))
    out.write(f"store {root}\nopen {url}\n")
    out.flush()
    if block:
        _wait_forever(application)
    return application
