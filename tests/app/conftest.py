"""Fixtures of the app tests: a real headless viser server, the app on a trial, a real Chromium.

Browser tests are marked `browser`. Without Playwright or Debian's chromium they are skipped with the
reason, except under CI (CI=true), where a missing browser fails them.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest
import viser

from emboalign_viz.app.server import serve
from emboalign_viz.app.state import AppState
from emboalign_viz.store.sessions import SessionStore
from tests.app.synthetic_trial import SyntheticTrial

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "browser: drives a real headless Chromium through Playwright")


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


@pytest.fixture
def make_app(tmp_path, server):
    """Build the app on `server` around a trial (a SyntheticTrial by default), stored under tmp_path."""
    apps = []

    def build(trial=None, *, recording=None, store_session=True):
        trial = trial or SyntheticTrial()
        session = None
        if store_session:
            session = SessionStore(tmp_path / "store").create(trial.config, "synthetic", task=trial.config.task)
        state = AppState(trial, session, recording=recording)
        app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
        apps.append(app)
        return app

    yield build
    for app in apps:
        app._stop.set()
        app.robot.close()
        if app.state is not None:
            app.state.close()


def _chromium() -> str | None:
    for c in CHROMIUM_CANDIDATES:
        if Path(c).exists():
            return c
    return shutil.which("chromium")


@pytest.fixture(scope="session")
def _playwright():
    """Playwright and the Chromium executable, started once for the session."""
    in_ci = os.environ.get("CI", "").lower() == "true"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        msg = "playwright is not installed (pip install playwright; the browser comes from apt: chromium)"
        pytest.fail(msg) if in_ci else pytest.skip(msg)
    exe = _chromium()
    if exe is None:
        msg = "no chromium at /usr/bin/chromium (apt-get install -y chromium)"
        pytest.fail(msg) if in_ci else pytest.skip(msg)
    pw = sync_playwright().start()
    yield pw, exe
    pw.stop()


@pytest.fixture
def browser_context_factory(_playwright):
    """A function opening a fresh persistent Chromium context (own profile dir).

    Every context a test opened is closed when the test ends: a page left open keeps drawing the 3D
    scene in software WebGL and takes the CPU from every later test.
    """
    pw, exe = _playwright
    contexts = []
    dirs = []

    def open_context(width: int = 1400, height: int = 900):
        d = tempfile.mkdtemp(prefix="emboalign-chromium-")
        dirs.append(d)
        ctx = pw.chromium.launch_persistent_context(
            d, executable_path=exe, headless=True, args=CHROMIUM_ARGS,
            viewport={"width": width, "height": height})
        contexts.append(ctx)
        return ctx

    yield open_context
    for c in contexts:
        try:
            c.close()
        except Exception:
            pass
    for d in dirs:
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS
