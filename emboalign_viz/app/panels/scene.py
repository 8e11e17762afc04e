"""The 3D scene and the time controls.

`SharedScene` owns what every browser sees the same: the observation's point cloud (loaded once),
the keypoints and the grasp. `client_scene.ClientScene` owns one browser's overlays, layer by layer.
`TimeControls` is the one time slider that drives the gallery, the overlays and the scene, with
play / pause, speed and keyboard shortcuts.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import viser

from emboalign_viz.app.panels.layers import KEYPOINTS_RGB
from emboalign_viz.app.state import SPEEDS, AppState
from pipeline.core.geometry import matrix_to_quat_wxyz
from pipeline.core.types import Keypoints, Observation

CLOUD = "/obs/cloud"
KEYPOINTS = "/obs/keypoints"
GRASP = "/plan/grasp"
GRIPPER_SIZE = (0.085, 0.02, 0.05)  # opening, finger thickness, finger length (m)
WORKSPACE_MARGIN = 2.5  # the default view's half-height at the keypoints, in keypoint-spread radii

# Shortcuts: (label, hotkey, description). Shown in the help overlay.
SHORTCUTS: tuple[tuple[str, str, str], ...] = (
    ("Play / pause", "space", "start or stop playback"),
    ("Next frame", "arrowright", "one frame forward"),
    ("Previous frame", "arrowleft", "one frame back"),
    ("First frame", "home", "jump to frame 0"),
    ("Last frame", "end", "jump to the last frame"),
    ("Next rollout", "arrowdown", "select the next rollout in rank order"),
    ("Previous rollout", "arrowup", "select the previous rollout in rank order"),
    ("Faster", "F", "double the playback speed (up to 4x)"),
    ("Slower", "S", "halve the playback speed (down to 0.25x)"),
    ("Next step", "N", "run the next pipeline stage"),
    ("Keyboard shortcuts", "H", "show this help"),
)
KEY_NAMES = {"space": "Space", "arrowright": "→", "arrowleft": "←", "arrowup": "↑", "arrowdown": "↓",
             "home": "Home", "end": "End"}


def help_markdown() -> str:
    """The keyboard shortcuts as a markdown table."""
    lines = ["| key | action |", "|---|---|"]
    lines += [f"| **{KEY_NAMES.get(k, k)}** | {label}: {d} |" for label, k, d in SHORTCUTS]
    lines.append("\nAlso in the command palette (Ctrl/Cmd + K).")
    return "\n".join(lines)


def observation_cloud(obs: Observation) -> tuple[np.ndarray, np.ndarray]:
    """Every valid depth pixel of the observation in the world frame, with its RGB colour."""
    from emboalign_viz.rerun_log import backproject_depth  # heavy: rerun_log loads rerun

    pts, idx = backproject_depth(obs.depth, obs.camera, max_points=obs.depth.size)
    colors = obs.rgb.reshape(-1, 3)[idx]
    return pts.astype(np.float32), colors


def workspace_camera(obs: Observation, kp: Keypoints | None,
                     fov: float = np.deg2rad(75.0)) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a viewer camera that sees the workspace from the observing camera's side.

    With keypoints it looks at their centre from the observing camera's direction, near enough that
    they fill the middle of a view of vertical field of view `fov` (never farther than 1.25 times the
    observing camera's distance); without, it stands 1.25 times as far as the observing camera from
    the middle of the observation's cloud.
    """
    T = np.asarray(obs.camera.T_world_cam)
    cam = T[:3, 3]
    xyz = None if kp is None or not kp.count else kp.xyz[np.isfinite(kp.xyz).all(axis=1)]
    if xyz is not None and len(xyz):
        target = xyz.mean(axis=0)
        away = cam - target
        far = float(np.linalg.norm(away))
        radius = max(float(np.max(np.linalg.norm(xyz - target, axis=1))), 0.05)
        d = min(WORKSPACE_MARGIN * radius / np.tan(fov / 2), 1.25 * far)
        return target + away / far * d, target
    pts, _ = observation_cloud(obs)
    target = np.median(pts, axis=0) if len(pts) else cam + T[:3, 2]
    return target + 1.25 * (cam - target), target


def gripper_segments(T_world_ee: np.ndarray, width: float = GRIPPER_SIZE[0]) -> np.ndarray:
    """(S, 2, 3) line segments of a simple parallel gripper: x closing, z approach (TCP at the origin)."""
    w, _, L = width / 2, GRIPPER_SIZE[1], GRIPPER_SIZE[2]
    local = np.array([
        [[-w, 0, 0], [-w, 0, -L]], [[w, 0, 0], [w, 0, -L]],  # fingers
        [[-w, 0, -L], [w, 0, -L]],  # palm
        [[0, 0, -L], [0, 0, -2 * L]],  # wrist
    ], dtype=np.float64)
    T = np.asarray(T_world_ee, dtype=np.float64)
    return (local @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def _wxyz_pos(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return matrix_to_quat_wxyz(np.asarray(T)[:3, :3]), np.asarray(T)[:3, 3]


class SharedScene:
    """Scene content that is session data, shown to every browser (viser replays it to late joiners).

    The observation's point cloud (sent once per observation), the keypoints and the grasp. What a
    browser may toggle on its own (tracks, xi0, xi*, labels) is drawn per browser by `ClientScene`;
    the cloud is too big to send to each, so its visibility is one setting for all browsers.
    """

    def __init__(self, server: viser.ViserServer, state: AppState) -> None:
        self.server = server
        self.state = state
        self.cloud = None
        self.cloud_visible = True
        self._cloud_key: int | None = None
        self._framed: tuple[int, bool] | None = None
        self._handles: dict[str, object] = {}
        self._drawn: dict[str, int] = {}
        server.scene.set_up_direction("+z")

    def update(self) -> None:
        """Add or refresh what changed; the cloud is sent once per observation."""
        scene = self.server.scene
        st = self.state
        obs = st.output("observation")
        kp = st.output("keypoints")
        with self.server.atomic():
            if obs is not None and self._cloud_key != id(obs):
                pts, colors = observation_cloud(obs)
                self.cloud = scene.add_point_cloud(CLOUD, points=pts, colors=colors, point_size=0.003,
                                                   precision="float32", visible=self.cloud_visible)
                self._cloud_key = id(obs)
                self._framed = None
            # The view frames the workspace once per observation, and again when its keypoints first come.
            framing = None if obs is None else (id(obs), kp is not None)
            if framing is not None and framing != self._framed:
                pos, look = workspace_camera(obs, kp, self.server.initial_camera.fov)
                self.server.initial_camera.position = tuple(pos)
                self.server.initial_camera.look_at = tuple(look)
                self.server.initial_camera.up = (0.0, 0.0, 1.0)
                self._framed = framing
            self._draw("kp", kp, self._keypoints)
            self._draw("grasp", st.output("grasp"), self._grasp)

    def set_cloud_visible(self, visible: bool) -> None:
        """Show or hide the observation's point cloud, in every browser."""
        self.cloud_visible = bool(visible)
        if self.cloud is not None:
            self.cloud.visible = self.cloud_visible

    def _draw(self, key: str, output, draw) -> None:
        """Draw `output` under `key` once per output object; remove the key's nodes when it is gone."""
        if output is None:
            self._set(key, False)
            self._drawn.pop(key, None)
        elif self._drawn.get(key) != id(output):
            draw(output)
            self._drawn[key] = id(output)

    def _set(self, key: str, shown) -> None:
        if not shown:
            for name in [n for n in self._handles if n.startswith(key + ":")]:
                self._handles.pop(name).remove()

    def _put(self, key: str, handle) -> None:
        # Adding a node under an existing name replaces it, so the old handle is only forgotten.
        self._handles[key] = handle

    def _keypoints(self, kp: Keypoints) -> None:
        # Their numbers are labels of each browser (`ClientScene`), placed clear of each other.
        scene = self.server.scene
        self._put("kp:points", scene.add_point_cloud(KEYPOINTS, points=kp.xyz.astype(np.float32),
                                                     colors=KEYPOINTS_RGB, point_size=0.012,
                                                     point_shape="circle", precision="float32"))

    def _grasp(self, grasp) -> None:
        scene = self.server.scene
        wxyz, pos = _wxyz_pos(grasp.T_world_grasp)
        self._put("grasp:frame", scene.add_frame(GRASP, wxyz=tuple(wxyz), position=tuple(pos), axes_length=0.05,
                                                 axes_radius=0.003))
        seg = gripper_segments(grasp.T_world_grasp, max(grasp.width, 0.02))
        self._put("grasp:gripper", scene.add_line_segments(f"{GRASP}_gripper", points=seg, colors=(20, 20, 20),
                                                           thickness=3.0, thickness_units="screen"))


class TimeControls:
    """The one time slider of a client, play / pause and speed, and the keyboard shortcuts."""

    def __init__(self, gui: viser.GuiApi, state: AppState, client_id: int, *,
                 on_frame: Callable[[int], None], on_rollout_step: Callable[[int], None],
                 on_next_stage: Callable[[], None]) -> None:
        self.gui = gui
        self.state = state
        self.client_id = client_id
        self._on_frame = on_frame
        self._on_rollout_step = on_rollout_step
        self._on_next_stage = on_next_stage
        self._updating = False
        n = max(state.n_frames(), 2)
        self.folder = gui.add_folder("Time", order=5)
        with self.folder:
            self.slider = gui.add_slider("Frame", min=0, max=n - 1, step=1, initial_value=0)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.speed = gui.add_button_group("Speed", [f"{s:g}x" for s in SPEEDS])
            self.speed_text = gui.add_markdown("speed **1x**")
            self.help_button = gui.add_button("Keyboard shortcuts", icon=viser.Icon.KEYBOARD)
        self.slider.on_update(self._slid)
        self.play_button.on_click(lambda _: self.toggle_play())
        self.speed.on_click(lambda ev: self.set_speed(float(ev.target.value.rstrip("x"))))
        self.help_button.on_click(lambda ev: self.show_help(ev.client))
        self.commands = []
        actions = {
            "Play / pause": self.toggle_play,
            "Next frame": lambda: self.step(1),
            "Previous frame": lambda: self.step(-1),
            "First frame": lambda: self.set_frame(0),
            "Last frame": lambda: self.set_frame(self.state.n_frames() - 1),
            "Next rollout": lambda: self._on_rollout_step(1),
            "Previous rollout": lambda: self._on_rollout_step(-1),
            "Faster": lambda: self.set_speed(min(SPEEDS[-1], self.state.client(self.client_id).speed * 2)),
            "Slower": lambda: self.set_speed(max(SPEEDS[0], self.state.client(self.client_id).speed / 2)),
            "Next step": self._on_next_stage,
        }
        for label, key, desc in SHORTCUTS:
            cmd = gui.add_command(label, description=desc, hotkey=key)
            fn = actions.get(label)
            if fn is None:
                cmd.on_trigger(lambda ev: self.show_help(ev.client))
            else:
                cmd.on_trigger(lambda ev, fn=fn: fn())
            self.commands.append(cmd)
        self.actions = actions

    # ---- actions (also what the shortcuts call) -------------------------------------------------

    def _slid(self, _event) -> None:
        if not self._updating:
            self.set_frame(int(self.slider.value))

    def set_frame(self, t: int) -> None:
        """Show frame `t` (clipped to the rollout) in this browser."""
        cs = self.state.client(self.client_id)
        n = self.state.n_frames()
        t = int(np.clip(t, 0, n - 1))
        changed = t != cs.frame
        cs.frame = t
        self._updating = True
        try:
            if self.slider.max != n - 1:
                self.slider.max = max(n - 1, 1)
            self.slider.value = t
        finally:
            self._updating = False
        if changed:
            self._on_frame(t)

    def step(self, d: int) -> None:
        """Step `d` frames, wrapping around at either end."""
        cs = self.state.client(self.client_id)
        self.set_frame((cs.frame + d) % self.state.n_frames())

    def toggle_play(self) -> None:
        """Start or pause playback in this browser."""
        cs = self.state.client(self.client_id)
        cs.playing = not cs.playing
        cs.frame_accum = 0.0
        self.play_button.label = "Pause" if cs.playing else "Play"
        self.play_button.icon = viser.Icon.PLAYER_PAUSE if cs.playing else viser.Icon.PLAYER_PLAY

    def set_speed(self, speed: float) -> None:
        """Set the playback speed to the nearest of SPEEDS."""
        speed = min(SPEEDS, key=lambda s: abs(s - speed))
        self.state.client(self.client_id).speed = speed
        self.speed_text.content = f"speed **{speed:g}x**"

    def tick(self, dt: float, fps: float) -> None:
        """Advance playback by dt seconds at fps * speed (called by the app's playback thread)."""
        cs = self.state.client(self.client_id)
        if not cs.playing:
            return
        cs.frame_accum += dt * fps * cs.speed
        steps = int(cs.frame_accum)
        if steps:
            cs.frame_accum -= steps
            self.set_frame((cs.frame + steps) % self.state.n_frames())

    def show_help(self, client) -> None:
        """Open the keyboard shortcuts dialog in `client` (or the server's GUI)."""
        gui = client.gui if client is not None else self.gui
        with gui.add_modal("Keyboard shortcuts") as modal:
            gui.add_markdown(help_markdown())
            gui.add_button("Close").on_click(lambda _: modal.close())

    def update(self) -> None:
        """The number of frames may have changed."""
        n = max(self.state.n_frames(), 2)
        if self.slider.max != n - 1:
            self.slider.max = n - 1
        cs = self.state.client(self.client_id)
        if cs.frame > n - 1:
            self.set_frame(n - 1)

    def remove(self) -> None:
        """Take the controls and their commands off the page."""
        self.folder.remove()
        for c in self.commands:
            c.remove()
