"""Setting up an imported scene entirely in the page, in a real headless Chromium.

The fixture is the embedded world rendered at full resolution as files (RGB PNG, 16-bit depth PNG, K,
T_base_cam, rollout mp4s and their depth), imported with no masks, program or rollouts. In the page:
two box masks through GrabCut (corners clicked on the image in the 3D view), keypoints proposed,
the grasp keypoint marked, the template program typed into the Constraints editor and applied, the
rollout videos and their depth loaded from folders, then "Run all" to a plan-only verdict.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from emboalign_viz.app.opening import open_state
from emboalign_viz.app.server import serve
from emboalign_viz.app.setup_actions import SetupOptions
from pipeline.graph.needs import requirements
from tests.app.synthetic_trial import open_page, type_into, wait_for
from tests.app.test_setup_panel import import_bare, truth_box
from tests.scene_import._scene import write_rollouts, write_scene

pytestmark = pytest.mark.browser


def _button(page, name: str) -> None:
    page.get_by_role("button", name=name).filter(visible=True).first.click()


SCALE = 1.5  # page pixels per image pixel: the whole image fits left of viser's control panel


def _look_through_the_camera(page, view, cam) -> None:
    """The page's camera at the observing camera, image pixel (cx, cy) at the canvas centre, SCALE page
    pixels per image pixel."""
    R, eye = cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3]
    c = page.locator("canvas").first.bounding_box()
    view.client.camera.position = tuple(eye)
    view.client.camera.look_at = tuple(eye + R[:, 2])
    view.client.camera.up_direction = tuple(-R[:, 1])
    view.client.camera.fov = float(2 * np.arctan(c["height"] / 2 / (SCALE * cam.K[1, 1])))  # vertical


def _click_pixel(page, cam, u: float, v: float) -> None:
    """Click where image pixel (u, v) is drawn on the canvas (looking through the camera)."""
    c = page.locator("canvas").first.bounding_box()
    x = c["x"] + c["width"] / 2 + (u - cam.K[0, 2]) * SCALE * cam.K[1, 1] / cam.K[0, 0]
    y = c["y"] + c["height"] / 2 + (v - cam.K[1, 2]) * SCALE
    page.mouse.click(x, y)


def _draw_box(page, view, cam, box) -> None:
    u0, v0, u1, v1 = box
    _click_pixel(page, cam, u0, v0)
    assert wait_for(lambda: "first corner" in view.setup.message.content, 10), view.setup.message.content
    _click_pixel(page, cam, u1, v1)
    assert wait_for(lambda: view.setup.box.value != "", 10)
    got = [float(x) for x in view.setup.box.value.split(",")]
    assert np.allclose(got, box, atol=4.0), (got, box)


def test_set_up_an_imported_scene_in_the_page_and_run_all(tmp_path, server, browser_context_factory, artifacts):
    scene = write_scene(tmp_path / "scene")
    h, w = scene.obs.rgb.shape[:2]
    videos, depth = write_rollouts(scene, n=4, t=24, fps=10.0, size=(w, h))
    state = open_state(import_bare(scene, tmp_path / "store")["session"])
    app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}",
                setup=SetupOptions(data_roots=(str(scene.root),)))
    try:
        assert state.trial.missing_input("keypoints")
        ctx = browser_context_factory(width=1900, height=900)
        page = open_page(ctx, app.url)
        assert wait_for(lambda: len(app.views) == 1, 10)
        view = next(iter(app.views.values()))
        page.get_by_role("tab", name="Scene setup").first.click()
        page.get_by_text("GrabCut").filter(visible=True).first.wait_for(timeout=10_000)
        assert "missing" in page.content()

        # Masks: box corners clicked on the image in the 3D view, GrabCut, named.
        cam = state.output("observation").camera
        _look_through_the_camera(page, view, cam)
        page.get_by_label("Click in the 3D view").click()
        assert wait_for(lambda: view.setup._pick_handle is not None, 10)
        time.sleep(1.5)  # the image and the camera reach the page
        for k, name in enumerate(("green_block", "red_block")):
            _draw_box(page, view, cam, truth_box(scene, name))
            type_into(page, "Object name", name)
            _button(page, "Add mask")
            n_masks = k + 1
            assert wait_for(lambda: len(state.output("observation").instance_names) == n_masks and not state.busy,
                            60), view.setup.message.content
            _button(page, "Clear box and points")
        obs = state.output("observation")
        assert sorted(obs.instance_names.values()) == ["green_block", "red_block"]
        assert obs.backend.endswith("+masks:opencv:grabcut")
        page.get_by_text("mask 2").filter(visible=True).first.wait_for(timeout=10_000)
        page.get_by_label("Click in the 3D view").click()
        time.sleep(0.5)
        page.screenshot(path=str(artifacts / "setup-masks-grabcut.png"))

        # Keypoints from the masks; the grasp keypoint on the green block; the template into the editor.
        _button(page, "Propose keypoints from the masks")
        assert wait_for(lambda: state.output("keypoints") is not None and not state.busy, 60)
        kp = state.output("keypoints")
        grasp = kp.object_names.index("green_block")
        type_into(page, "Grasp keypoint #", str(grasp))
        assert wait_for(lambda: int(view.setup.grasp.value) == grasp, 10)
        _button(page, "Start from template")
        assert wait_for(lambda: f"grasp_keypoint = {grasp}" in view.constraints.editor.value, 10)
        template = view.constraints.editor.value

        # The program typed into the Constraints editor (the template, its tolerance loosened), applied.
        page.get_by_role("tab", name="Constraints").first.click()
        editor = page.locator("textarea").filter(has_text="def ").filter(visible=True).first
        editor.wait_for(timeout=10_000)
        program = template.replace(") - 0.02", ") - 0.05")
        editor.fill(program)
        n = len(state.edit_results)
        _button(page, "Apply")
        assert wait_for(lambda: len(state.edit_results) > n and not state.busy, 60)
        prog = state.trial.program
        assert prog.source == program and prog.grasp_keypoint == grasp and prog.origin == "edit"

        # Rollouts and their depth from folders on the server.
        page.get_by_role("tab", name="Scene setup").first.click()
        type_into(page, "Videos folder", str(videos))
        _button(page, "Load videos")
        assert wait_for(lambda: state.output("rollouts") is not None and not state.busy, 60), view.setup.message.content
        assert state.output("rollouts").count == 4
        type_into(page, "Depth folder", str(depth))
        _button(page, "Load depth")
        assert wait_for(lambda: "rollout depth from" in view.setup.message.content and not state.busy, 60)
        assert all(r.present for r in requirements(state.trial)), requirements(state.trial)

        # Run all, to a plan-only verdict.
        _button(page, "Run all")
        assert wait_for(lambda: state.trial.state("execute") == "done" and not state.busy, 240), \
            [(r.stage, r.state, r.error or r.note) for r in state.rows()]
        verdict = state.trial.outputs["execute"].verdict
        assert verdict.source == "plan-only", verdict
        page.get_by_text("plan-only").filter(visible=True).first.wait_for(timeout=10_000)
        stored = state.session.latest_record("execute", "done")  # a plan is not a judged verdict: only the stage
        assert stored.backend == "plan-only" and state.session.load_output("execute").verdict.source == "plan-only"
        time.sleep(0.5)
        page.screenshot(path=str(artifacts / "setup-run-all-plan-only.png"))
    finally:
        app._stop.set()
        state.close()
