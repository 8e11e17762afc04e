"""The app in a real headless Chromium: load the page, press "Next step" through every stage."""

from __future__ import annotations

import time

import numpy as np
import pytest

from emboalign_viz.app.opening import demo_state
from emboalign_viz.app.server import serve
from pipeline.core.config import PipelineConfig
from pipeline.core.types import STAGES
from tests.app.synthetic_trial import open_page, wait_for

pytestmark = pytest.mark.browser


def test_press_next_step_through_every_stage(make_app, browser_context_factory, artifacts):
    app = make_app()
    ctx = browser_context_factory()
    page = open_page(ctx, app.url)
    assert wait_for(lambda: len(app.views) == 1, 10)
    view = next(iter(app.views.values()))
    page.screenshot(path=str(artifacts / "app-start.png"))
    for i, stage in enumerate(STAGES):
        button = page.get_by_role("button", name="Next step").first
        assert wait_for(lambda: button.is_enabled(), 10), f"Next step disabled before {stage}"
        button.click()
        assert wait_for(lambda: app.state.trial.state(stage) == "done" and not app.state.busy, 20), stage
    assert all(app.state.trial.state(s) == "done" for s in STAGES)
    # The page shows the stage bar's states (markdown rendered in the DOM).
    page.get_by_text("Execute").first.wait_for(timeout=5_000)
    assert wait_for(lambda: "✓ done" in page.content(), 5)
    # Pick the rejected rollout and step a frame with the keyboard shortcut.
    view.select_rollout(0)
    page.mouse.click(700, 450)  # focus the canvas so that hotkeys go to the page, not an input
    page.keyboard.press("ArrowRight")
    assert wait_for(lambda: app.state.client(view.client_id).frame == 1, 5)
    time.sleep(0.5)
    page.screenshot(path=str(artifacts / "app-all-stages.png"))


def test_two_pages_keep_their_own_frame(make_app, browser_context_factory, artifacts):
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    ctx = browser_context_factory()
    p1 = open_page(ctx, app.url)
    p2 = open_page(ctx, app.url)
    assert wait_for(lambda: len(app.views) == 2, 10)
    v1, v2 = list(app.views.values())
    v1.time.set_frame(2)
    v2.time.set_frame(4)
    v2.select_rollout(0)
    assert app.state.client(v1.client_id).frame == 2 and app.state.client(v2.client_id).frame == 4
    assert app.state.selected_rollout(v1.client_id) == 2 and app.state.selected_rollout(v2.client_id) == 0
    p1.screenshot(path=str(artifacts / "app-page1.png"))
    p2.screenshot(path=str(artifacts / "app-page2.png"))


def test_real_demo_page(tmp_path, server, browser_context_factory, artifacts):
    """The embedded tabletop in the browser: the observation cloud, then every stage the pipeline runs."""
    state = demo_state(store=tmp_path, config=PipelineConfig(n_rollouts=6, n_frames=24))
    app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
    try:
        ctx = browser_context_factory()
        page = open_page(ctx, app.url)
        page.get_by_role("button", name="Run all").first.click()
        assert wait_for(lambda: state.busy, 5) or state.trial.next_stage() is None
        assert state.wait_idle(120)
        assert wait_for(lambda: len(app.views) == 1, 5)
        view = next(iter(app.views.values()))
        view.time.set_frame(12)
        time.sleep(1.0)
        page.screenshot(path=str(artifacts / "app-real-demo.png"))
        assert state.trial.state("rollouts") in ("done", "reused")
    finally:
        app._stop.set()
        state.close()


def test_click_on_the_image_in_the_3d_view_picks_the_pixel(make_app, browser_context_factory, artifacts):
    """A real click in the page's 3D view, on the image shown on the camera's image plane."""
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    ctx = browser_context_factory()
    page = open_page(ctx, app.url)
    assert wait_for(lambda: len(app.views) == 1, 10)
    view = next(iter(app.views.values()))
    cam = app.state.trial.outputs["observation"].camera
    R, eye = cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3]
    # Look through the observing camera: the canvas centre is then its optical axis, pixel (cx, cy).
    view.client.camera.position = tuple(eye)
    view.client.camera.look_at = tuple(eye + R[:, 2])
    view.client.camera.up_direction = tuple(-R[:, 1])
    view.client.camera.fov = float(2 * np.arctan(cam.height / 2 / cam.K[1, 1]))
    view.keypoints.pick_3d.value = True
    time.sleep(1.5)  # the image and the camera reach the page
    box = page.locator("canvas").first.bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    panel = view.keypoints
    assert wait_for(lambda: "picked pixel" in panel.message.content, 10), panel.message.content
    assert abs(panel.u.value - cam.K[0, 2]) < 2.0 and abs(panel.v.value - cam.K[1, 2]) < 2.0, (panel.u.value, panel.v.value)
    page.screenshot(path=str(artifacts / "keypoint-pick-3d.png"))
