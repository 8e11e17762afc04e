"""The "Scene setup" tab: what an imported scene still lacks, and the actions that add it.

A table lists, for every stage that can lack input, what it needs and whether it is there
(`pipeline.graph.needs.requirements`). Below it, one folder per kind of input:

- Masks: draw a box (two corner clicks on the image shown in the 3D view, as the Keypoints tab picks
  pixels, or typed), click foreground / background points, name the object, then Add; segment a mask
  again, rename or delete it. SAM / SAM2 segments when its weights are configured, else OpenCV GrabCut
  (the panel says which). The masks are drawn over the image, with the keypoints and the grasp keypoint.
- Keypoints: proposed from the masks, or placed in the Keypoints tab; the grasp keypoint marked.
- Constraints: "Start from template" fills the Constraints tab's editor; a ReKep folder; or the VLM at
  an endpoint and model typed here (its key only ever from the environment).
- Rollouts: a folder of videos or a video command; their depth as a folder of files or a depth backend.

Every action is `emboalign_viz.app.setup_actions.SceneSetup`'s: checked here, applied on the worker.
"""

from __future__ import annotations

import os
from typing import Callable

import cv2
import numpy as np
import viser

from emboalign_viz.app.image_pick import ImagePlane, camera_image_plane, pixel_from_ray
from emboalign_viz.app.setup_actions import SceneSetup, SetupOptions
from pipeline.constraints.openai import (
    DEFAULT_BASE_URL,
    DEFAULT_MODEL,
    ENV_API_KEY,
    ENV_BASE_URL,
    ENV_MODEL,
)
from pipeline.core.geometry import matrix_to_quat_wxyz
from pipeline.core.types import STAGE_TITLES, Keypoints, Observation
from pipeline.graph.needs import requirements

NONE = "–"
CLICK_MODES = ("box corners", "foreground point", "background point")
# Mask tints: away from pure red / green / blue, the colours objects on a table tend to have.
PALETTE = np.array([(0, 200, 255), (255, 0, 255), (255, 165, 0), (255, 255, 0), (160, 100, 255),
                    (0, 255, 180), (255, 120, 170), (170, 255, 60), (120, 200, 255), (255, 200, 120)], np.uint8)
BOX_RGB, FG_RGB, BG_RGB, GRASP_RGB = (255, 220, 0), (0, 255, 0), (255, 0, 0), (255, 255, 255)


def parse_numbers(text: str, n: int | None = None) -> list[float]:
    """Numbers separated by commas, semicolons or spaces; ValueError when not `n` of them (if given)."""
    parts = [p for p in text.replace(",", " ").replace(";", " ").split() if p]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{text!r}: expected numbers separated by commas") from None
    if not all(np.isfinite(vals)) or (n is not None and len(vals) != n):
        raise ValueError(f"{text!r}: expected {n} finite numbers" if n else f"{text!r}: finite numbers expected")
    return vals


def setup_picture(obs: Observation, kp: Keypoints | None = None, grasp: int | None = None,
                  box: tuple[float, ...] | None = None, corner: tuple[float, float] | None = None,
                  points: tuple[tuple[float, float, int], ...] = (), scale: int | None = None) -> np.ndarray:
    """The RGB with every mask tinted and named, the keypoints (the grasp keypoint ringed), and the
    pending prompt: the box (yellow), its first corner, foreground (green) and background (red) points.
    Small images are drawn `scale` times larger (default: 2 below 640 pixels wide) so the labels read."""
    s = scale or (2 if obs.rgb.shape[1] < 640 else 1)
    img = cv2.resize(np.ascontiguousarray(obs.rgb, dtype=np.uint8), None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
    ids = cv2.resize(np.asarray(obs.instance_masks, np.int32).astype(np.float32), None, fx=s, fy=s,
                     interpolation=cv2.INTER_NEAREST).astype(np.int32)

    def px(u: float, v: float) -> tuple[int, int]:
        return round(u * s), round(v * s)

    for iid, name in sorted(obs.instance_names.items()):
        m = ids == iid
        if not m.any():
            continue
        colour = PALETTE[(iid - 1) % len(PALETTE)]
        img[m] = (0.55 * img[m] + 0.45 * colour).astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, tuple(int(c) for c in colour), 2)
        vv, uu = np.nonzero(m)
        at = (int(uu.mean()) - 20, int(vv.min()) - 4 if vv.min() > 14 else int(vv.max()) + 14)
        cv2.putText(img, f"{iid} {name}", at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, f"{iid} {name}", at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    if kp is not None:
        for k in range(kp.count):
            p = px(kp.uv[k, 0], kp.uv[k, 1])
            cv2.circle(img, p, 3, (255, 255, 255), -1, cv2.LINE_AA)
            cv2.putText(img, str(k), (p[0] + 4, p[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                        cv2.LINE_AA)
            if k == grasp:
                cv2.circle(img, p, 9, GRASP_RGB, 2, cv2.LINE_AA)
                cv2.putText(img, "grasp", (p[0] + 10, p[1] + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, GRASP_RGB, 1,
                            cv2.LINE_AA)
    if box is not None:
        u0, v0, u1, v1 = box
        cv2.rectangle(img, px(min(u0, u1), min(v0, v1)), px(max(u0, u1), max(v0, v1)), BOX_RGB, 2)
    if corner is not None:
        cv2.drawMarker(img, px(*corner), BOX_RGB, cv2.MARKER_CROSS, 14, 2)
    for u, v, lab in points:
        cv2.circle(img, px(u, v), 4, FG_RGB if lab else BG_RGB, -1, cv2.LINE_AA)
    return img


def requirements_markdown(trial) -> str:
    """The requirements as a table: stage, input, there or not, what it is / what to do."""
    lines = ["| stage | needs | | detail |", "|---|---|---|---|"]
    for r in requirements(trial):
        mark = "✓" if r.present else "✗ **missing**"
        detail = r.detail.replace("|", "\\|")
        lines.append(f"| {STAGE_TITLES.get(r.stage, r.stage)} | {r.what} | {mark} | {detail} |")
    return "\n".join(lines)


class SetupPanel:
    """The "Scene setup" tab of one client.

    Args:
        gui: the GUI API to build in.
        state: the app store.
        notify: shows a short message to this client.
        options: the app's `SetupOptions` (data roots, SAM, commands).
        fill_editor: puts a program into this client's Constraints editor.
        scene: this client's scene (the clickable image); None: typed values only.
        prefix: this client's subtree in the scene.
    """

    PICK_DEPTH_M = 0.11  # just in front of the Keypoints tab's pick image (0.12), so both can be shown

    def __init__(self, gui: viser.GuiApi, state, notify: Callable[[str], None], options: SetupOptions | None = None,
                 fill_editor: Callable[[str], None] | None = None, scene: viser.SceneApi | None = None,
                 prefix: str = "/client") -> None:
        self.state = state
        self._notify_user = notify
        self._fill_editor = fill_editor
        self._scene = scene
        self._pick_name = f"{prefix}/setup_pick"
        self._pick_handle = None
        self._plane: ImagePlane | None = None
        self._corner: tuple[float, float] | None = None
        self._points: list[tuple[float, float, int]] = []
        self._drawn: tuple | None = None
        self.actions = SceneSetup(state, options, report=self._reported)
        self.needs_folder = gui.add_folder("What this scene needs", order=20)
        with self.needs_folder:
            self.needs = gui.add_markdown("")
            self.message = gui.add_markdown("")
        self.masks_folder = gui.add_folder("Masks", order=21)
        with self.masks_folder:
            self.segmenter = gui.add_markdown("")
            self.picture = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="masks", format="jpeg")
            self.pick_3d = gui.add_checkbox("Click in the 3D view", False, disabled=scene is None,
                                            hint="show the image on the camera's image plane; clicks there "
                                                 "set the box corners or the points")
            self.click_mode = gui.add_dropdown("A click sets", CLICK_MODES, initial_value=CLICK_MODES[0])
            self.box = gui.add_text("Box u0, v0, u1, v1", "", hint="two corners in pixels, e.g. 200, 150, 320, 260")
            self.points = gui.add_text("Points", "", hint="u, v, label; ... (label 1 foreground, 0 background)")
            self.clear_button = gui.add_button("Clear box and points", icon=viser.Icon.ERASER)
            self.name = gui.add_text("Object name", "", hint="e.g. red_block")
            self.add_button = gui.add_button("Add mask", icon=viser.Icon.PLUS, color="blue")
            self.mask_pick = gui.add_dropdown("Mask", [NONE], initial_value=NONE)
            self.resegment_button = gui.add_button("Segment it again from the box / points", icon=viser.Icon.WAND)
            self.rename_button = gui.add_button("Rename it to the object name", icon=viser.Icon.PENCIL)
            self.delete_button = gui.add_button("Delete mask", icon=viser.Icon.TRASH, color="red")
        self.kp_folder = gui.add_folder("Keypoints", order=22)
        with self.kp_folder:
            self.kp_text = gui.add_markdown("")
            self.propose_button = gui.add_button("Propose keypoints from the masks", icon=viser.Icon.SPARKLES)
            self.grasp = gui.add_number("Grasp keypoint #", 0, min=0, step=1)
            self.grasp_button = gui.add_button("Mark as the grasp keypoint", icon=viser.Icon.HAND_GRAB)
        self.program_folder = gui.add_folder("Constraint program", order=23)
        with self.program_folder:
            self.template_button = gui.add_button("Start from template", icon=viser.Icon.TEMPLATE)
            self.rekep = gui.add_text("ReKep folder", "", hint="a folder on the server under the allowed roots")
            self.rekep_button = gui.add_button("Load ReKep folder", icon=viser.Icon.FOLDER_OPEN)
            self.vlm_url = gui.add_text("VLM endpoint", os.environ.get(ENV_BASE_URL, DEFAULT_BASE_URL))
            self.vlm_model = gui.add_text("VLM model", os.environ.get(ENV_MODEL, DEFAULT_MODEL))
            self.vlm_key = gui.add_markdown(self._key_text())
            self.vlm_button = gui.add_button("Ask the VLM", icon=viser.Icon.MESSAGE_CHATBOT)
        self.rollouts_folder = gui.add_folder("Rollouts and their depth", order=24)
        with self.rollouts_folder:
            self.roots_text = gui.add_markdown("")
            self.videos = gui.add_text("Videos folder", "", hint="one video file per rollout")
            self.videos_button = gui.add_button("Load videos", icon=viser.Icon.MOVIE)
            self.video_cmd = gui.add_text("Video command", "", hint="command:TEMPLATE, e.g. command:python gen.py "
                                                                    "--image {image} --n {n} --out {out_dir}")
            self.video_cmd_button = gui.add_button("Use the video command", icon=viser.Icon.TERMINAL)
            self.depth = gui.add_text("Depth folder", "", hint="one (T, H, W) .npy or folder of frames per rollout")
            self.depth_button = gui.add_button("Load depth", icon=viser.Icon.FOLDER_OPEN)
            self.depth_name = gui.add_text("Depth backend", "", hint="depth-anything[:CHECKPOINT] or command:TEMPLATE")
            self.depth_name_button = gui.add_button("Use the depth backend", icon=viser.Icon.SETTINGS)
        self._wire()
        self.update()

    def _wire(self) -> None:
        a = self.actions
        updates = [(self.pick_3d, self._show_pick_image), (self.box, self._redraw), (self.points, self._redraw)]
        clicks = [  # (handle, action): handles are not hashable
            (self.clear_button, self.clear_prompt),
            (self.add_button, self.add_mask),
            (self.resegment_button, lambda: self.add_mask(replace=True)),
            (self.rename_button, lambda: self._on_mask(lambda i: a.rename(i, self.name.value))),
            (self.delete_button, lambda: self._on_mask(a.delete)),
            (self.propose_button, lambda: self._show(a.propose_keypoints())),
            (self.grasp_button, lambda: self._show(a.set_grasp_keypoint(int(self.grasp.value)))),
            (self.template_button, self.start_from_template),
            (self.rekep_button, lambda: self._show(a.load_rekep(self.rekep.value))),
            (self.vlm_button, lambda: self._show(a.ask_vlm(self.vlm_url.value, self.vlm_model.value))),
            (self.videos_button, lambda: self._show(a.load_rollouts(self.videos.value))),
            (self.video_cmd_button, lambda: self._show(a.choose_backend("video", self.video_cmd.value))),
            (self.depth_button, lambda: self._show(a.load_rollout_depth(self.depth.value))),
            (self.depth_name_button, lambda: self._show(a.choose_backend("depth", self.depth_name.value))),
        ]
        for handle, fn in updates:
            handle.on_update(self._guarded(fn))
        for handle, fn in clicks:
            handle.on_click(self._guarded(fn))

    def _guarded(self, fn: Callable[[], object]) -> Callable[[object], None]:
        """A callback that turns anything the page sent that the action did not expect into a message."""
        def call(_event) -> None:
            try:
                fn()
            except Exception as e:  # a bad value from the browser never reaches viser's thread as an error
                self._show((False, f"{type(e).__name__}: {e}"))

        return call

    # ---- actions ------------------------------------------------------------------------------

    def _show(self, result: tuple[bool, str]) -> bool:
        ok, msg = result
        self.message.content = msg if ok else f"⚠ {msg}"
        if not ok:
            self._notify_user(msg)
        return ok

    def _reported(self, text: str) -> None:
        """What a queued action did (called from the worker)."""
        self.message.content = text
        self._notify_user(text.replace("**", ""))

    def prompt(self) -> tuple[list[float] | None, list[tuple[float, float]], list[int]]:
        """(box or None, points, labels) from the typed fields; ValueError names the bad one."""
        box = parse_numbers(self.box.value, 4) if self.box.value.strip() else None
        pts, labels = [], []
        for item in (p for p in self.points.value.split(";") if p.strip()):
            vals = parse_numbers(item)
            if len(vals) not in (2, 3):
                raise ValueError(f"point {item.strip()!r}: expected u, v or u, v, label")
            pts.append((vals[0], vals[1]))
            labels.append(int(vals[2]) if len(vals) == 3 else 1)
        if box is None and not pts:
            raise ValueError("draw a box or click a point on the object first")
        return box, pts, labels

    def add_mask(self, replace: bool = False) -> bool:
        """Segment the typed / clicked box and points as a new mask (or the selected one again)."""
        iid = self._selected_mask()
        if replace and iid is None:
            return self._show((False, "pick the mask to segment again"))
        try:
            box, pts, labels = self.prompt()
        except ValueError as e:
            return self._show((False, str(e)))
        name = self.name.value
        if replace and not name.strip():
            name = self.state.trial.outputs["observation"].instance_names.get(iid, "")
        ok = self._show(self.actions.segment(name, box, pts, labels, replace_id=iid if replace else None))
        if ok:
            self.message.content = f"segmenting **{name}** with {self.actions.segmenter_name}…"
        return ok

    def _on_mask(self, fn: Callable[[int], tuple[bool, str]]) -> bool:
        iid = self._selected_mask()
        if iid is None:
            return self._show((False, "pick a mask first"))
        return self._show(fn(iid))

    def _selected_mask(self) -> int | None:
        val = self.mask_pick.value
        try:
            return None if val == NONE else int(val.split(" ", 1)[0])
        except ValueError:
            return None

    def start_from_template(self) -> bool:
        """Fill the Constraints tab's editor with a template program over the current keypoints."""
        ok, text = self.actions.template(int(self.grasp.value))
        if not ok:
            return self._show((ok, text))
        if self._fill_editor is not None:
            self._fill_editor(text)
        return self._show((True, ("the template is in the **Constraints** tab's editor: edit it there and "
                                  "press **Apply**")))

    def clear_prompt(self) -> None:
        """Forget the box, its first corner and the points."""
        self._corner = None
        self._points = []
        self.box.value = ""
        self.points.value = ""
        self._redraw()

    # ---- clicks in the 3D view ------------------------------------------------------------------

    def pick_at(self, ray_origin, ray_direction) -> tuple[float, float] | None:
        """A click in the 3D view: a box corner or a point, as "A click sets" says (None: missed)."""
        if self._plane is None:
            return None
        uv = pixel_from_ray(self._plane, ray_origin, ray_direction)
        if uv is None:
            self._show((False, "the click missed the image"))
            return None
        u, v = round(uv[0], 1), round(uv[1], 1)
        mode = self.click_mode.value
        if mode == CLICK_MODES[0]:
            if self._corner is None:
                self._corner = (u, v)
                self.message.content = f"first corner **({u:g}, {v:g})**: click the opposite corner"
            else:
                (u0, u1), (v0, v1) = sorted((self._corner[0], u)), sorted((self._corner[1], v))
                self._corner = None
                self.box.value = f"{u0:g}, {v0:g}, {u1:g}, {v1:g}"
                self.message.content = f"box **{self.box.value}**: name the object and press **Add mask**"
        else:
            lab = 1 if mode == CLICK_MODES[1] else 0
            self.points.value = "; ".join(p for p in (self.points.value.strip(), f"{u:g}, {v:g}, {lab}") if p)
            self.message.content = f"{'foreground' if lab else 'background'} point **({u:g}, {v:g})** added"
        self._redraw()
        return uv

    def _show_pick_image(self) -> None:
        if self._pick_handle is not None:
            self._pick_handle.remove()
            self._pick_handle = None
        obs = self.state.output("observation")
        if self._scene is None or not self.pick_3d.value or obs is None:
            self._plane = None
            return
        plane = camera_image_plane(obs.camera, self.PICK_DEPTH_M)
        self._plane = plane
        handle = self._scene.add_image(
            self._pick_name, self._picture(obs), render_width=plane.render_width, render_height=plane.render_height,
            format="jpeg", wxyz=tuple(matrix_to_quat_wxyz(plane.T_world_plane[:3, :3])),
            position=tuple(plane.T_world_plane[:3, 3]), cast_shadow=False, receive_shadow=False)
        handle.on_click(lambda event: self.pick_at(event.ray_origin, event.ray_direction))
        self._pick_handle = handle

    # ---- redraw -----------------------------------------------------------------------------------

    def _picture(self, obs: Observation) -> np.ndarray:
        try:
            box = tuple(parse_numbers(self.box.value, 4)) if self.box.value.strip() else None
        except ValueError:
            box = None
        try:
            _, pts, labels = self.prompt()
            points = tuple((u, v, lab) for (u, v), lab in zip(pts, labels))
        except ValueError:
            points = ()
        kp = self.state.output("keypoints")
        prog = self.state.trial.program
        grasp = prog.grasp_keypoint if prog is not None else None
        return setup_picture(obs, kp, grasp, box, self._corner, points)

    def _redraw(self) -> None:
        obs = self.state.output("observation")
        if obs is None:
            return
        img = self._picture(obs)
        self.picture.image = img
        if self._pick_handle is not None:
            self._pick_handle.image = img

    def _key_text(self) -> str:
        env = next((k for k in ENV_API_KEY if os.environ.get(k)), None)
        return (f"API key: from `{env}` (set; never shown or stored)" if env else
                f"API key: none (`{ENV_API_KEY[0]}` / `{ENV_API_KEY[1]}` unset; fine for a local server)")

    def update(self) -> None:
        """Redraw from the store (a stage ran, or a setup action made a new version)."""
        trial = self.state.trial
        obs = self.state.output("observation")
        self.needs.content = requirements_markdown(trial)
        self.segmenter.content = f"Masks by **{self.actions.options.segmenter_label()}**"
        self.roots_text.content = f"Allowed folders: {self.actions.roots.describe()}"
        names = dict(obs.instance_names) if obs is not None else {}
        options = [NONE] + [f"{k} {v}" for k, v in sorted(names.items())]
        if list(self.mask_pick.options) != options:
            keep = self.mask_pick.value if self.mask_pick.value in options else NONE
            self.mask_pick.options = options
            self.mask_pick.value = keep
        kp = self.state.output("keypoints")
        prog = trial.program
        g = prog.grasp_keypoint if prog is not None else None
        self.kp_text.content = (
            (f"**{kp.count} keypoints** (version {kp.version})" if kp is not None else "_no keypoints yet_")
            + (f" · grasp keypoint **{g}**" if g is not None else " · no grasp keypoint named")
            + "  \nPlace, move or delete keypoints by clicking in the **Keypoints** tab.")
        if kp is not None:
            self.grasp.max = max(kp.count - 1, 0)
        self.vlm_key.content = self._key_text()
        key = (id(obs), id(kp), g)
        if obs is not None and key != self._drawn:
            self._drawn = key
            self._redraw()
        if self.pick_3d.value and obs is not None and self._pick_handle is None:
            self._show_pick_image()

    def remove(self) -> None:
        """Take the tab's folders and the pick image off the page."""
        if self._pick_handle is not None:
            self._pick_handle.remove()
        for f in (self.needs_folder, self.masks_folder, self.kp_folder, self.program_folder, self.rollouts_folder):
            f.remove()
