"""The 3D scene and the time controls.

`SharedScene` owns what every browser sees the same: the observation's point cloud (loaded once),
the keypoints with their indices, the grasp, xi0 and xi* with frames along them. `ClientScene` owns one
browser's overlays under its own subtree: the selected rollout's 3D keypoint tracks, the keypoints and
the gripper at the current frame. `TimeControls` is the one time slider that drives the gallery, the
overlays and the scene, with play / pause, speed and keyboard shortcuts.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import viser

from emboalign_viz.app.state import SPEEDS, AppState
from pipeline.core.geometry import matrix_to_quat_wxyz
from pipeline.core.types import Keypoints, Observation, Trajectory

CLOUD = "/obs/cloud"
KEYPOINTS = "/obs/keypoints"
GRASP = "/plan/grasp"
XI0 = "/plan/xi0"
XI_OPT = "/plan/xi_opt"
GRIPPER_SIZE = (0.085, 0.02, 0.05)  # opening, finger thickness, finger length (m)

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


def workspace_camera(obs: Observation, kp: Keypoints | None) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a viewer camera that sees the workspace: behind the observing camera."""
    T = np.asarray(obs.camera.T_world_cam)
    if kp is not None and kp.count:
        target = np.nanmean(kp.xyz, axis=0)
    else:
        pts, _ = observation_cloud(obs)
        target = np.median(pts, axis=0) if len(pts) else T[:3, 3] + T[:3, 2]
    cam = T[:3, 3]
    position = target + 1.25 * (cam - target)
    return position, target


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
    """Scene content that is session data, shown to every browser (viser replays it to late joiners)."""

    def __init__(self, server: viser.ViserServer, state: AppState) -> None:
        self.server = server
        self.state = state
        self.cloud = None
        self._cloud_key: int | None = None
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
                                                   precision="float32")
                self._cloud_key = id(obs)
                pos, look = workspace_camera(obs, kp)
                self.server.initial_camera.position = tuple(pos)
                self.server.initial_camera.look_at = tuple(look)
                self.server.initial_camera.up = (0.0, 0.0, 1.0)
            self._draw("kp", kp, self._keypoints)
            self._draw("grasp", st.output("grasp"), self._grasp)
            self._draw("xi0", st.output("retarget"), lambda t: self._trajectory(XI0, t, (40, 120, 255)))
            opt = st.output("optimize")
            self._draw("xi_opt", None if opt is None else opt.trajectory,
                       lambda t: self._trajectory(XI_OPT, t, (255, 140, 0)))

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
        scene = self.server.scene
        self._put("kp:points", scene.add_point_cloud(KEYPOINTS, points=kp.xyz.astype(np.float32),
                                                     colors=(255, 40, 200), point_size=0.012,
                                                     point_shape="circle", precision="float32"))
        for k in range(kp.count):
            self._put(f"kp:label{k}", scene.add_label(f"{KEYPOINTS}/label_{k}", str(k),
                                                     position=tuple(kp.xyz[k] + np.array([0, 0, 0.015]))))
        stale = [n for n in self._handles if n.startswith("kp:label") and int(n[8:]) >= kp.count]
        for n in stale:
            self._handles.pop(n).remove()

    def _grasp(self, grasp) -> None:
        scene = self.server.scene
        wxyz, pos = _wxyz_pos(grasp.T_world_grasp)
        self._put("grasp:frame", scene.add_frame(GRASP, wxyz=tuple(wxyz), position=tuple(pos), axes_length=0.05,
                                                 axes_radius=0.003))
        seg = gripper_segments(grasp.T_world_grasp, max(grasp.width, 0.02))
        self._put("grasp:gripper", scene.add_line_segments(f"{GRASP}_gripper", points=seg, colors=(20, 20, 20),
                                                           thickness=3.0, thickness_units="screen"))

    def _trajectory(self, name: str, traj: Trajectory, color: tuple[int, int, int]) -> None:
        scene = self.server.scene
        key = "xi0" if name == XI0 else "xi_opt"
        T = np.asarray(traj.T_world_ee)
        pos = T[:, :3, 3]
        self._put(f"{key}:line", scene.add_spline_catmull_rom(f"{name}/line", points=pos, color=color,
                                                               thickness=3.0, thickness_units="screen"))
        step = max(1, len(T) // 12)
        sub = T[::step]
        wxyzs = np.stack([matrix_to_quat_wxyz(m[:3, :3]) for m in sub])
        self._put(f"{key}:frames", scene.add_batched_axes(f"{name}/frames", batched_wxyzs=wxyzs,
                                                          batched_positions=sub[:, :3, 3], axes_length=0.025,
                                                          axes_radius=0.0015))
        self._put(f"{key}:label", scene.add_label(f"{name}/label", "xi0" if key == "xi0" else "xi*",
                                                  position=tuple(pos[-1] + np.array([0, 0, 0.02]))))


class ClientScene:
    """One browser's overlays: the selected rollout's 3D tracks and where everything is at frame t."""

    def __init__(self, scene: viser.SceneApi, state: AppState, client_id: int, prefix: str) -> None:
        self.scene = scene
        self.state = state
        self.client_id = client_id
        self.prefix = prefix
        self.tracks = None
        self.now = None
        self.gripper = None
        self.gripper_frame = None
        self._rollout: int | None = None

    def update(self) -> None:
        """The selected rollout changed (or its data did): redraw its tracks, then the frame."""
        i = self.state.selected_rollout(self.client_id)
        lifted = self.state.trial.outputs.get("depth")
        tr3 = None if lifted is None or i is None else lifted.get(i)
        self._rollout = i if tr3 is not None else None
        if tr3 is None:
            for h in (self.tracks, self.now):
                if h is not None:
                    h.visible = False
        else:
            xyz = np.asarray(tr3.xyz, dtype=np.float64)
            seg = np.stack([xyz[:-1], xyz[1:]], axis=2).reshape(-1, 2, 3)  # (T-1)*K segments
            ok = np.isfinite(seg).all(axis=(1, 2))
            colors = np.tile(np.array([[0, 200, 255]], np.uint8), (len(seg), 1))
            bad = self._violating_mask(i, xyz.shape[0])
            if bad is not None:
                per_seg = np.repeat(bad[1:], xyz.shape[1])
                colors[per_seg] = (255, 30, 30)
            colors = np.repeat(colors[:, None, :], 2, axis=1)
            self.tracks = self.scene.add_line_segments(f"{self.prefix}/tracks", points=seg[ok].astype(np.float32),
                                                       colors=colors[ok], thickness=2.0, thickness_units="screen")
        self.redraw_frame()

    def _violating_mask(self, i: int, T: int) -> np.ndarray | None:
        sel = self.state.output("selection")
        cost = None if sel is None else sel.cost(i)
        if cost is None:
            return None
        mask = np.zeros(T, bool)
        for v in cost.violations:
            for t in v.timesteps:
                if 0 <= t < T:
                    mask[t] = True
        return mask

    def redraw_frame(self) -> None:
        """Move the frame-following overlays to the client's current frame."""
        t = self.state.client(self.client_id).frame
        lifted = self.state.trial.outputs.get("depth")
        tr3 = None if lifted is None or self._rollout is None else lifted.get(self._rollout)
        if tr3 is not None:
            tt = int(np.clip(t, 0, tr3.xyz.shape[0] - 1))
            p = np.asarray(tr3.xyz[tt], dtype=np.float32)
            ok = np.isfinite(p).all(axis=1)
            bad = self._violating_mask(self._rollout, tr3.xyz.shape[0])
            color = (255, 30, 30) if bad is not None and bad[tt] else (0, 200, 255)
            if self.now is None:
                self.now = self.scene.add_point_cloud(f"{self.prefix}/now", points=p[ok], colors=color,
                                                      point_size=0.014, point_shape="circle", precision="float32")
            else:
                self.now.points = p[ok]
                self.now.colors = np.tile(np.array(color, np.uint8), (int(ok.sum()), 1))
                self.now.visible = True
        traj = self._trajectory()
        if traj is not None:
            T = np.asarray(traj.T_world_ee)
            tt = int(np.clip(t, 0, len(T) - 1))
            grasp = self.state.output("grasp")
            width = max(grasp.width, 0.02) if grasp is not None else GRIPPER_SIZE[0]
            seg = gripper_segments(T[tt], width)
            wxyz, pos = _wxyz_pos(T[tt])
            if self.gripper is None:
                self.gripper = self.scene.add_line_segments(f"{self.prefix}/gripper", points=seg,
                                                            colors=(255, 140, 0), thickness=4.0, thickness_units="screen")
                self.gripper_frame = self.scene.add_frame(f"{self.prefix}/gripper_frame", wxyz=tuple(wxyz),
                                                          position=tuple(pos), axes_length=0.04, axes_radius=0.002)
            else:
                self.gripper.points = seg
                self.gripper_frame.wxyz = tuple(wxyz)
                self.gripper_frame.position = tuple(pos)
                self.gripper.visible = self.gripper_frame.visible = True
        elif self.gripper is not None:
            self.gripper.visible = self.gripper_frame.visible = False

    def _trajectory(self) -> Trajectory | None:
        opt = self.state.output("optimize")
        if opt is not None:
            return opt.trajectory
        return self.state.output("retarget")

    def remove(self) -> None:
        """Take this browser's scene objects off the scene."""
        for h in (self.tracks, self.now, self.gripper, self.gripper_frame):
            if h is not None:
                try:
                    h.remove()
                except Exception:
                    pass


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
