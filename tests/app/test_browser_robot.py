"""The Robot tab in a real headless Chromium: start the simulated controller, pre-flight, confirm, send."""

from __future__ import annotations

import time

import pytest

from emboalign_viz.app.opening import demo_state
from emboalign_viz.app.server import serve
from pipeline.core.config import PipelineConfig
from pipeline.robot.dispatch import DispatchConfig
from tests.app.synthetic_trial import open_page, wait_for

pytestmark = pytest.mark.browser


def test_dispatch_from_the_page_to_the_simulated_controller(tmp_path, server, browser_context_factory, artifacts):
    state = demo_state(store=tmp_path, config=PipelineConfig(n_rollouts=6, n_frames=24, seed=9))
    app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
    # Looser limits here, though the stream runs in the link's own process: the controller is the app's own
    # "Start simulated controller", which runs inside this busy test process (app, viser server, stages, with
    # a browser beside it), and its 8 ms tick stalls there: feedback gaps past 100 ms (seen: 172 ms) and an
    # arm lagging its commands by more than 0.08 rad (seen: 0.10-0.18 rad). That is the stand-in arm starved,
    # not the stream, and this test is about the page's flow. The defaults are checked under load with the
    # controller in its own process in tests/robot/test_dispatch_under_load.py.
    app.robot.config = DispatchConfig(feedback_timeout_s=0.5, max_tracking_error_rad=0.3)
    try:
        state.submit("all")
        assert state.wait_idle(180)
        assert state.output("optimize") is not None
        ctx = browser_context_factory()
        page = open_page(ctx, app.url)
        assert wait_for(lambda: len(app.views) == 1, 10)
        page.get_by_role("tab", name="Robot").click()
        page.get_by_role("button", name="Start simulated controller").click()
        assert wait_for(lambda: app.robot.client is not None and app.robot.feedback() is not None, 10)
        page.get_by_role("button", name="Pre-flight").click()
        assert wait_for(lambda: app.robot.prepared is not None, 20)
        assert app.robot.prepared.preflight.ok, [c.detail for c in app.robot.prepared.preflight.failures]
        dispatch = page.get_by_role("button", name="Dispatch…")
        assert wait_for(lambda: dispatch.is_enabled(), 10)
        dispatch.click()
        send = page.get_by_role("button", name="Send to the robot")
        send.wait_for(timeout=10_000)
        page.screenshot(path=str(artifacts / "robot-confirm.png"))
        send.click()
        assert wait_for(lambda: app.robot.last_record is not None and not app.robot.dispatching, 120)
        assert app.robot.last_record.outcome == "completed", app.robot.last_record.reason
        assert state.wait_idle(30)
        assert wait_for(lambda: state.session.verdicts() and state.session.verdicts()[-1].source
                        == "simulated-controller", 10)
        view = next(iter(app.views.values()))
        assert wait_for(lambda: "dispatch completed" in view.robot.message.content, 5), view.robot.message.content
        page.get_by_text("dispatch completed").first.wait_for(timeout=5_000)
        time.sleep(1.0)
        page.screenshot(path=str(artifacts / "robot-dispatched.png"))
    finally:
        app._stop.set()
        app.robot.close()
        state.close()
