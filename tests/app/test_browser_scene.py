"""The 3D view of a finished embedded-tabletop trial in a real headless Chromium: the default layers,
screenshots, and the "Other rollouts' tracks" checkbox clicked in the page."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from PIL import Image

from emboalign_viz.app.opening import demo_state
from emboalign_viz.app.panels.labels import ViewCamera, box_gap, label_size_px
from emboalign_viz.app.server import serve
from pipeline.core.config import PipelineConfig
from tests.app.synthetic_trial import open_page, wait_for

pytestmark = pytest.mark.browser

WIDTH, HEIGHT = 1920, 1080


def _page_px(cam: ViewCamera, xyz: np.ndarray, canvas: dict) -> np.ndarray:
    """(N, 2) page pixels (x right, y down) of world points on the 3D canvas (right of the docked panel)."""
    px, _ = cam.project(xyz)
    cx, cy = canvas["x"] + canvas["width"] / 2, canvas["y"] + canvas["height"] / 2
    return np.stack([cx + px[:, 0], cy - px[:, 1]], axis=1)


def _seen(img: np.ndarray, xy: np.ndarray, rgb, radius: int = 4, tol: int = 40) -> bool:
    x, y = int(round(xy[0])), int(round(xy[1]))
    patch = img[max(0, y - radius):y + radius + 1, max(0, x - radius):x + radius + 1, :3].astype(int)
    return bool(patch.size) and bool((np.abs(patch - np.array(rgb)).max(axis=-1) <= tol).any())


def _settled_screenshot(page, path, timeout: float = 60.0) -> np.ndarray:
    """Screenshots until two in a row agree (the page fades the scene in, slowly in software WebGL)."""
    prev = None
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        page.screenshot(path=str(path))
        img = np.asarray(Image.open(path).convert("RGB"))
        if prev is not None and np.abs(img.astype(int) - prev).mean() < 0.5:
            return img
        prev = img.astype(int)
        time.sleep(0.3)
    raise AssertionError(f"the page did not settle in {timeout} s")


def _label_gaps(sc, cam: ViewCamera) -> float:
    shown = [p for p in sc.labels.placed.values() if p.visible]
    px, _ = cam.project(np.array([p.position for p in shown]))
    boxes = [(x, y, x + label_size_px(p.text)[0], y + label_size_px(p.text)[1]) for p, (x, y) in zip(shown, px)]
    assert len(boxes) >= 2, [p.key for p in shown]
    return min(box_gap(a, b) for a, b in itertools.combinations(boxes, 2))


def test_the_3d_view_shows_the_selected_rollout_and_shows_the_others_on_request(tmp_path, server,
                                                                                 browser_context_factory, artifacts):
    state = demo_state(store=tmp_path, config=PipelineConfig(n_rollouts=6, n_frames=24, lift_all=True))
    app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
    try:
        state.submit("all")
        assert state.wait_idle(240)
        lifted = state.output("depth").tracks
        assert len(lifted) == 6
        ctx = browser_context_factory(WIDTH, HEIGHT)
        page = open_page(ctx, app.url)
        assert wait_for(lambda: len(app.views) == 1, 10)
        view = next(iter(app.views.values()))
        sc = view.scene
        selected = state.selected_rollout(view.client_id)
        assert selected == state.output("selection").selection.accepted
        time.sleep(3.0)  # the scene reaches the page; the labels are placed again for its camera

        # Default layers: the selected rollout, its violation marks, xi0 and xi*; not the others, not the iterate.
        nodes = sc.node_visible()
        p = f"/client{view.client_id}"
        for name in (f"{p}/tracks", f"{p}/ee_path", f"{p}/xi0/line", f"{p}/xi_opt/line", f"{p}/labels/xi0",
                     f"{p}/labels/xi_opt"):
            assert nodes.get(name) is True, name
        assert f"{p}/other_tracks" not in nodes and view.optimizer.line is None
        assert app.shared.cloud.visible
        # The tracks node holds the selected rollout's paths only.
        xyz = np.asarray(next(t for t in lifted if t.rollout == selected).xyz)
        assert len(sc.tracks.points) == int(np.isfinite(np.stack([xyz[:-1], xyz[1:]], 2)).all(axis=(2, 3)).sum())
        # Every timestep the decision table lists is marked, in its constraint's colour.
        cost = state.output("selection").cost(selected)
        listed = sorted((t, v.constraint) for v in cost.violations for t in v.timesteps)
        assert sorted((m.t, m.name) for m in sc.mark_list) == listed
        assert len(sc.marks.points) == len(listed) > 0
        # Labels: no two closer than 3 px through the page's own camera.
        cam = ViewCamera.of(view.client)
        assert cam.height_px == HEIGHT
        assert _label_gaps(sc, cam) >= 3.0 - 1e-6
        img = _settled_screenshot(page, artifacts / "scene-3d-default.png")
        # The marks are drawn where the server put them: some mark's colour is at its projected pixel.
        canvas = page.locator("canvas").first.bounding_box()
        assert canvas["height"] == HEIGHT and canvas["width"] == view.client.camera.image_width
        marks_px = _page_px(cam, np.asarray(sc.marks.points), canvas)
        cols = np.asarray(sc.marks.colors).reshape(-1, 3)
        assert any(_seen(img, xy, c) for xy, c in zip(marks_px, cols))

        # Click "Other rollouts' tracks" in the page: the other five rollouts appear.
        box = page.get_by_label("Other rollouts' tracks")
        box.click()
        assert wait_for(lambda: sc.others is not None and sc.others.visible, 10)
        assert sc.layers.shown("others") and not sc.layers.shown("iterates")
        n_other = sum(int(np.isfinite(np.stack([t.xyz[:-1], t.xyz[1:]], 2)).all(axis=(2, 3)).sum())
                      for t in lifted if t.rollout != selected)
        assert len(sc.others.points) == n_other > 0
        assert sc.node_visible()[f"{p}/tracks"] is True  # the selected one stays
        _settled_screenshot(page, artifacts / "scene-3d-other-rollouts.png")
        box.click()
        assert wait_for(lambda: not sc.others.visible, 10)

        # The camera backs off: the labels are placed again for it and still keep 3 px apart.
        before = {k: q.position.copy() for k, q in sc.labels.placed.items()}
        look = np.asarray(view.client.camera.look_at)
        view.client.camera.position = tuple(look + 2.5 * (np.asarray(view.client.camera.position) - look))
        assert wait_for(lambda: any(not np.allclose(sc.labels.placed[k].position, before[k]) for k in before), 10)
        assert wait_for(lambda: _label_gaps(sc, ViewCamera.of(view.client)) >= 3.0 - 1e-6, 10)
    finally:
        app._stop.set()
        state.close()
