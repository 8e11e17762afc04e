"""The keypoints panel: the numbered image the VLM saw, crowded labels flagged, and keypoint edits.

Move, add, delete and renumber keypoints. viser 1.1.1 reports no clicks on a GUI image, so a pixel is
picked by clicking the same image shown in the 3D view on the camera's image plane ("Pick in the 3D
view", `emboalign_viz.app.image_pick`), or typed; either way it is previewed as a yellow cross. Each edit runs on the
app's worker thread (never beside a running stage) through `Trial.set_keypoints`: a new version,
stored in the session, and everything that reads keypoints goes stale in the stage bar.
"""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np
import viser

from emboalign_viz.app.image_pick import ImagePlane, camera_image_plane, pixel_from_ray
from emboalign_viz.app.state import AppState
from pipeline.core.geometry import matrix_to_quat_wxyz
from pipeline.core.types import STAGE_TITLES, STAGES, Keypoints, Observation
from pipeline.keypoints import edits as ke

SCALE = 2  # the image is shown upscaled so that the highlights stay readable
CROWDED_RGB = (230, 30, 30)
SELECTED_RGB = (0, 200, 255)
TARGET_RGB = (255, 220, 0)
NONE = "–"

Edit = Callable[[Observation, Keypoints], Keypoints]


def keypoint_image(kp: Keypoints, selected: int | None = None, target: tuple[float, float] | None = None,
                   scale: int = SCALE) -> np.ndarray:
    """The annotated image (as the VLM saw it) upscaled, with crowded pairs ringed in red and joined,
    the selected keypoint ringed in cyan and a pending move / add target as a yellow cross."""
    img = cv2.resize(np.ascontiguousarray(kp.annotated_rgb), None, fx=scale, fy=scale,
                     interpolation=cv2.INTER_NEAREST)
    r = 9 * scale

    def px(k: int) -> tuple[int, int]:
        return int(round(kp.uv[k, 0] * scale)), int(round(kp.uv[k, 1] * scale))

    for i, j in kp.crowded:
        cv2.line(img, px(i), px(j), CROWDED_RGB, 2, cv2.LINE_AA)
    for k in sorted({k for pair in kp.crowded for k in pair}):
        cv2.circle(img, px(k), r, CROWDED_RGB, 2, cv2.LINE_AA)
    if selected is not None and 0 <= selected < kp.count:
        cv2.circle(img, px(selected), r + 4, SELECTED_RGB, 2, cv2.LINE_AA)
    if target is not None and all(np.isfinite(target)):
        p = (int(round(target[0] * scale)), int(round(target[1] * scale)))
        cv2.drawMarker(img, p, TARGET_RGB, cv2.MARKER_CROSS, 14, 2)
    return img


def crowded_markdown(kp: Keypoints) -> str:
    """The crowded label pairs in words (the paper's VLM keypoint-referring failure mode)."""
    if not kp.crowded:
        return "✓ no crowded labels: every number stands clear of the others"
    pairs = ", ".join(f"**{i}–{j}**" for i, j in kp.crowded)
    return (f"⚠ **{len(kp.crowded)} crowded label pair(s)**: {pairs} (ringed in red). Labels this close can be "
            "misread by the VLM (failure mode *VLM keypoint referring*): move one apart or delete it.")


def keypoints_table(kp: Keypoints) -> str:
    """The keypoints as a markdown table (⚠ marks a crowded keypoint)."""
    crowded = {k for pair in kp.crowded for k in pair}
    lines = ["| # | object | kind | u, v (px) | x, y, z (m) |", "|---|---|---|---|---|"]
    for k in range(kp.count):
        x, y, z = kp.xyz[k]
        flag = " ⚠" if k in crowded else ""
        lines.append(f"| {k}{flag} | {kp.object_names[k]} | {kp.kinds[k]} | {kp.uv[k, 0]:.1f}, {kp.uv[k, 1]:.1f} | "
                     f"{x:.3f}, {y:.3f}, {z:.3f} |")
    return "\n".join(lines)


def option_label(kp: Keypoints, k: int) -> str:
    """The dropdown label of keypoint k."""
    return f"{k} · {kp.object_names[k]}"


class KeypointsPanel:
    """The "Keypoints" tab of one client.

    Args:
        gui: the GUI API to build in.
        state: the app store.
        notify: shows a short message to this client.
        scene: this client's scene, where "Pick in the 3D view" shows the clickable image (None: typed only).
        prefix: this client's subtree in the scene.
    """

    PICK_DEPTH_M = 0.12  # the clickable image sits on the camera's image plane this far in front of it

    def __init__(self, gui: viser.GuiApi, state: AppState, notify: Callable[[str], None],
                 scene: viser.SceneApi | None = None, prefix: str = "/client") -> None:
        self.state = state
        self._scene = scene
        self._pick_name = f"{prefix}/keypoint_pick"
        self._pick_handle = None
        self._plane: ImagePlane | None = None
        self._notify_user = notify
        self._kp: Keypoints | None = None
        self._selected: int | None = None
        self._updating = False
        self.folder = gui.add_folder("Keypoints the VLM saw", order=30)
        with self.folder:
            self.header = gui.add_markdown("")
            self.image = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="annotated image", format="png",
                                       visible=False)
            self.crowded = gui.add_markdown("", visible=False)
            self.table = gui.add_markdown("", visible=False)
        self.edit_folder = gui.add_folder("Edit keypoints", order=31)
        with self.edit_folder:
            self.pick = gui.add_dropdown("Keypoint", [NONE], initial_value=NONE)
            self.pick_3d = gui.add_checkbox("Pick in the 3D view", False, disabled=scene is None,
                                            hint="show the image on the camera's image plane in the scene; "
                                                 "a click there sets u, v")
            self.u = gui.add_number("u (px)", 0.0, step=0.5)
            self.v = gui.add_number("v (px)", 0.0, step=0.5)
            self.move_button = gui.add_button("Move to u, v", icon=viser.Icon.ARROWS_MOVE)
            self.add_button = gui.add_button("Add at u, v", icon=viser.Icon.PLUS)
            self.delete_button = gui.add_button("Delete keypoint", icon=viser.Icon.TRASH, color="red")
            self.swap_with = gui.add_number("Swap with #", 0, min=0, step=1)
            self.swap_button = gui.add_button("Swap numbers", icon=viser.Icon.ARROWS_EXCHANGE)
            self.order = gui.add_text("New order", "", hint="old index of each new number, e.g. 2, 0, 1, 3")
            self.order_button = gui.add_button("Apply order", icon=viser.Icon.SORT_ASCENDING_NUMBERS)
            self.ltr_button = gui.add_button("Renumber left to right", icon=viser.Icon.ARROW_RIGHT)
            self.message = gui.add_markdown("")
        self.versions_folder = gui.add_folder("Keypoint versions", order=32, expand_by_default=False)
        with self.versions_folder:
            self.versions = gui.add_markdown("")
        self.pick.on_update(self._picked)
        self.pick_3d.on_update(lambda _: self._show_pick_image())
        self.u.on_update(lambda _: self._redraw_image())
        self.v.on_update(lambda _: self._redraw_image())
        self.move_button.on_click(lambda _: self.move(self._selected, self.u.value, self.v.value))
        self.add_button.on_click(lambda _: self.add(self.u.value, self.v.value))
        self.delete_button.on_click(lambda _: self.delete(self._selected))
        self.swap_button.on_click(lambda _: self.swap(self._selected, int(self.swap_with.value)))
        self.order_button.on_click(lambda _: self.reorder_text(self.order.value))
        self.ltr_button.on_click(lambda _: self.edit("renumbered left to right", ke.renumber_left_to_right))
        self._buttons = (self.move_button, self.add_button, self.delete_button, self.swap_button,
                         self.order_button, self.ltr_button)

    # ---- edits ---------------------------------------------------------------------------------

    def edit(self, label: str, fn: Edit) -> bool:
        """Check `fn` on the current keypoints now, then apply it on the worker as a new version."""
        obs, kp = self.state.output("observation"), self.state.output("keypoints")
        if obs is None or kp is None:
            return self._say("keypoints have not run yet: press **Next step** until Keypoints is done")
        try:
            fn(obs, kp)
        except ke.KeypointEditError as e:
            return self._say(str(e))

        def job() -> None:
            trial = self.state.trial
            try:  # against the newest version (another browser may have edited meanwhile)
                new = fn(trial.outputs["observation"], trial.outputs["keypoints"])
            except ke.KeypointEditError as e:
                self._say(str(e))
                return
            saved = trial.set_keypoints(new, note=label)
            self.message.content = f"version **{saved.version}**: {label}"

        ok, msg = self.state.submit_edit(f"keypoints: {label}", job)
        if not ok:
            return self._say(msg)
        return True

    def move(self, index: int | None, u: float, v: float) -> bool:
        """Move keypoint `index` to pixel (u, v); a new keypoints version."""
        if index is None:
            return self._say("pick the keypoint to move")
        return self.edit(f"moved {index} to ({u:g}, {v:g})", lambda o, k: ke.move_keypoint(o, k, index, u, v))

    def add(self, u: float, v: float) -> bool:
        """Add a keypoint at pixel (u, v); a new keypoints version."""
        return self.edit(f"added at ({u:g}, {v:g})", lambda o, k: ke.add_keypoint(o, k, u, v))

    def delete(self, index: int | None) -> bool:
        """Delete keypoint `index`; a new keypoints version."""
        if index is None:
            return self._say("pick the keypoint to delete")
        return self.edit(f"deleted {index}", lambda o, k: ke.delete_keypoint(o, k, index))

    def swap(self, i: int | None, j: int) -> bool:
        """Swap the numbers of keypoints i and j; a new keypoints version."""
        if i is None:
            return self._say("pick the keypoint to renumber")
        return self.edit(f"swapped {i} and {j}", lambda o, k: ke.swap_keypoints(o, k, i, j))

    def reorder_text(self, text: str) -> bool:
        """Renumber the keypoints in the order typed (e.g. "2, 0, 1"); a new keypoints version."""
        kp = self.state.output("keypoints")
        if kp is None:
            return self._say("keypoints have not run yet")
        try:
            order = ke.parse_order(text, kp.count)
        except ke.KeypointEditError as e:
            return self._say(str(e))
        return self.edit(f"renumbered as {order}", lambda o, k: ke.reorder_keypoints(o, k, order))

    def select(self, index: int | None) -> None:
        """Pick keypoint `index` for this browser: u, v take its position."""
        kp = self._kp
        if kp is None or index is None or not 0 <= index < kp.count:
            self._selected = None
            self._redraw_image()
            return
        self._selected = int(index)
        self._updating = True
        try:
            self.pick.value = option_label(kp, self._selected)
            self.u.value = float(round(kp.uv[index, 0], 2))
            self.v.value = float(round(kp.uv[index, 1], 2))
        finally:
            self._updating = False
        self._redraw_image()

    def _picked(self, _event) -> None:
        if self._updating or self._kp is None:
            return
        val = self.pick.value
        idx = next((k for k in range(self._kp.count) if option_label(self._kp, k) == val), None)
        self.select(idx)

    # ---- picking in the 3D view ---------------------------------------------------------------

    def pick_at(self, ray_origin, ray_direction) -> tuple[float, float] | None:
        """A click in the 3D view: the pixel the ray hit on the image becomes u, v (None: missed)."""
        if self._plane is None:
            return None
        uv = pixel_from_ray(self._plane, ray_origin, ray_direction)
        if uv is None:
            self._say("the click missed the image")
            return None
        self.u.value = float(round(uv[0], 1))
        self.v.value = float(round(uv[1], 1))
        what = (f"**Move to u, v** moves keypoint {self._selected}, " if self._selected is not None else "")
        self.message.content = f"picked pixel **({uv[0]:.1f}, {uv[1]:.1f})**: {what}**Add at u, v** adds one there"
        self._redraw_image()
        return uv

    def _show_pick_image(self) -> None:
        obs = self.state.output("observation")
        if self._pick_handle is not None:
            self._pick_handle.remove()
            self._pick_handle = None
        if self._scene is None or not self.pick_3d.value or self._kp is None or obs is None:
            self._plane = None
            return
        plane = camera_image_plane(obs.camera, self.PICK_DEPTH_M)
        self._plane = plane
        handle = self._scene.add_image(
            self._pick_name, self._pick_picture(), render_width=plane.render_width,
            render_height=plane.render_height, format="jpeg",
            wxyz=tuple(matrix_to_quat_wxyz(plane.T_world_plane[:3, :3])),
            position=tuple(plane.T_world_plane[:3, 3]), cast_shadow=False, receive_shadow=False)
        handle.on_click(lambda event: self.pick_at(event.ray_origin, event.ray_direction))
        self._pick_handle = handle

    def _pick_picture(self) -> np.ndarray:
        target = (float(self.u.value), float(self.v.value))
        return keypoint_image(self._kp, self._selected, target, scale=2)

    def _say(self, text: str) -> bool:
        self.message.content = f"_{text}_"
        self._notify_user(text)
        return False

    # ---- redraw --------------------------------------------------------------------------------

    def update(self) -> None:
        """Redraw from the store (a stage ran, or an edit made a new version)."""
        kp = self.state.output("keypoints")
        changed = kp is not self._kp
        self._kp = kp
        self.versions.content = self._versions_markdown()
        has = kp is not None
        for h in (self.image, self.crowded, self.table):
            h.visible = has
        for b in self._buttons + (self.pick, self.u, self.v, self.swap_with, self.order):
            b.disabled = not has
        if not has:
            self.header.content = "_keypoints not run yet: press **Next step** until Keypoints is done_"
            return
        rec = self.state.trial.records.get("keypoints")
        stale = [STAGE_TITLES[s] for s in STAGES if self.state.trial.state(s) == "stale"]
        edited = kp.backend == ke.EDIT_BACKEND
        self.header.content = (
            f"**{kp.count} keypoints** · version **{kp.version}** (current"
            f"{', edited' if edited else ''}) · `{rec.backend if rec else kp.backend}`"
            + (f"  \n⚠ stale after the edit: {', '.join(stale)} (re-run them: **Next step** / **Run all**)"
               if stale else ""))
        self.crowded.content = crowded_markdown(kp)
        self.table.content = keypoints_table(kp)
        self._updating = True
        try:
            self.pick.options = [NONE] + [option_label(kp, k) for k in range(kp.count)]
            self.swap_with.max = max(kp.count - 1, 0)
        finally:
            self._updating = False
        if self._selected is not None and self._selected >= kp.count:
            self._selected = None
        if self.pick_3d.value and self._pick_handle is None:
            self._show_pick_image()
        if not changed:  # another stage ran: keep what this browser typed in u, v
            self._redraw_image()
            return
        self.select(self._selected)
        if self._selected is None:
            self._updating = True
            try:
                self.pick.value = NONE
            finally:
                self._updating = False

    def _redraw_image(self) -> None:
        if self._kp is None:
            return
        target = (float(self.u.value), float(self.v.value))
        if self._selected is not None and np.allclose(target, self._kp.uv[self._selected], atol=0.01):
            target = None
        self.image.image = keypoint_image(self._kp, self._selected, target)
        if self._pick_handle is not None:
            self._pick_handle.image = self._pick_picture()
        self.image.label = (f"as the VLM saw it · {len(self._kp.crowded)} crowded pair(s) ringed in red"
                            + (" · yellow cross: u, v" if target is not None else ""))

    def _versions_markdown(self) -> str:
        session = self.state.session
        if session is None:
            return "_this session is not stored: only the current version is kept_"
        recs = [r for r in session.records("keypoints") if r.state == "done"]
        if not recs:
            return "_no stored version yet_"
        lines = ["| version | origin | backend | note |", "|---|---|---|---|"]
        for n, r in enumerate(recs):
            cur = " ← current" if n == len(recs) - 1 else ""
            note = r.note.replace("|", "\\|")
            lines.append(f"| v{r.version}{cur} | {r.origin} | `{r.backend}` | {note} |")
        return "\n".join(lines) + "\n\nEvery version stays in the session folder (`keypoints/vN`)."

    def remove(self) -> None:
        """Take the tab's folders and the pick plane off the page."""
        if self._pick_handle is not None:
            self._pick_handle.remove()
        self.folder.remove()
        self.edit_folder.remove()
        self.versions_folder.remove()
