"""The "Robot" tab: connect to a Nova 2 (or the simulated controller), check, dry-run and dispatch.

`RobotScene` draws the arm in a scene (the shared scene follows the live feedback; a browser's own
subtree shows its dry run). `DispatchPanel` is one browser's controls over the app's `RobotLink`:
host and port, connect / disconnect, live state, pre-flight checks, the arm projected into the camera
image (to check the camera-to-robot calibration), "Dry run", and "Dispatch…", which is enabled only
when the pre-flight passes and this browser holds the robot, and asks for confirmation in a dialog
that lists what will be sent. "Stop" and "Emergency stop" stay visible while connected.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np
import viser

from emboalign_viz.app.panels.calibration import CalibrationPanel
from emboalign_viz.app.robot_link import SOURCES, RobotLink
from emboalign_viz.app.robot_view import GRIPPER_CENTRE_TCP, GRIPPER_HALF_EXTENTS, ROBOT_RGB, link_meshes, project_robot
from emboalign_viz.app.state import AppState
from pipeline.core.geometry import matrix_to_quat_wxyz
from pipeline.robot.dispatch import dry_run_frames, scene_cloud

DRY_RUN_FPS = 30.0


class RobotScene:
    """The arm as one mesh per link under `root` in `scene`; `show(q)` only moves the link frames."""

    def __init__(self, scene: viser.SceneApi, model, root: str, color=ROBOT_RGB, opacity: float | None = None) -> None:
        self.model = model
        self.root = root
        self._frames: dict[str, viser.FrameHandle] = {}
        for name, (v, f) in link_meshes().items():
            fr = scene.add_frame(f"{root}/{name}", show_axes=False)
            scene.add_mesh_simple(f"{root}/{name}/mesh", v, f, color=color, opacity=opacity, cast_shadow=False)
            self._frames[name] = fr
        tcp = scene.add_frame(f"{root}/tcp", show_axes=True, axes_length=0.05, axes_radius=0.003)
        scene.add_box(f"{root}/tcp/gripper", dimensions=tuple(2 * np.array(GRIPPER_HALF_EXTENTS)),
                      color=(200, 200, 210), position=GRIPPER_CENTRE_TCP, opacity=opacity)
        self._frames["tcp"] = tcp
        self.q: np.ndarray | None = None

    def show(self, q: np.ndarray) -> None:
        """Pose every link frame at the joint angles `q` (rad)."""
        poses = self.model.link_poses(np.asarray(q, dtype=np.float64))
        for name, fr in self._frames.items():
            T = poses[name]
            fr.wxyz = tuple(matrix_to_quat_wxyz(T[:3, :3]))
            fr.position = tuple(T[:3, 3])
        self.q = np.asarray(q, dtype=np.float64).copy()

    def set_visible(self, visible: bool) -> None:
        """Show or hide the whole arm."""
        for fr in self._frames.values():
            fr.visible = visible

    def remove(self) -> None:
        """Take the arm off the scene."""
        for fr in self._frames.values():
            fr.remove()


def preflight_markdown(prepared) -> str:
    """The pre-flight checks of a prepared trial as a table (a hint when there is no plan)."""
    if prepared is None:
        return "_no plan yet: press **Pre-flight**_"
    pf = prepared.preflight
    lines = [("✓ **pre-flight passed**" if pf.ok else f"✗ **pre-flight failed** ({len(pf.failures)} check(s))"),
             "", "| check | | detail |", "|---|---|---|"]
    for c in pf.checks:
        where = f" (waypoint {c.waypoint})" if c.waypoint is not None else ""
        detail = str(c.detail).replace("|", "\\|")
        lines.append(f"| {c.name} | {'✓' if c.ok else '✗'} | {detail}{where} |")
    return "\n".join(lines)


def status_markdown(st, client_id: int) -> str:
    """The link's live state (holder, mode, joints, errors, dispatch progress) for one browser."""
    if not st.connected:
        return "_not connected_ · connect to a controller, or start the simulated one"
    holder = ("**this browser**" if st.holder == client_id else f"another browser (#{st.holder})")
    lines = [f"**{st.host}** ({st.kind}) · held by {holder}"]
    if st.mode is not None:
        lines.append(f"mode **{st.mode}** {st.mode_name}")
    if st.q_deg is not None:
        lines.append("joints (deg) " + ", ".join(f"{x:.1f}" for x in st.q_deg))
    if st.tool_pose is not None:
        lines.append("tool (mm, deg) " + ", ".join(f"{x:.1f}" for x in st.tool_pose))
    if st.dispatching:
        lines.append(f"⏵ dispatching {st.progress}")
    if st.priority:
        lines.append(f"streaming in its own process ({st.priority})")
    if st.errors:
        lines.append(f"⚠ {st.errors}")
    if st.last_outcome:
        lines.append(f"last dispatch: {st.last_outcome}")
    return "  \n".join(lines)


class DispatchPanel:
    """One browser's Robot tab.

    Args:
        gui, scene: this client's GUI and scene.
        state: the app store; link: the app's `RobotLink`.
        client_id: this browser; notify: a short message to it.
    """

    def __init__(self, gui: viser.GuiApi, scene: viser.SceneApi, state: AppState, link: RobotLink, client_id: int,
                 notify: Callable[[str], None], prefix: str = "/client") -> None:
        self.gui, self.scene, self.state, self.link = gui, scene, state, link
        self.client_id = client_id
        self._notify_user = notify
        self._prefix = prefix
        self._dry: RobotScene | None = None
        self._dry_stop = threading.Event()
        self._dry_thread: threading.Thread | None = None
        self.modal = None
        self._shown_record = link.last_record
        self._last_status = 0.0
        self.folder = gui.add_folder("Robot (Nova 2)", order=60)
        with self.folder:
            self.status = gui.add_markdown("")
            self.host = gui.add_text("Host", "127.0.0.1")
            self.dash_port = gui.add_number("Dashboard port", 29999, min=1, max=65535, step=1)
            self.fb_port = gui.add_number("Feedback port", 30004, min=1, max=65535, step=1)
            self.kind = gui.add_dropdown("Controller", tuple(SOURCES), initial_value="simulated controller")
            self.connect_button = gui.add_button("Connect", icon=viser.Icon.PLUG_CONNECTED)
            self.sim_button = gui.add_button("Start simulated controller", icon=viser.Icon.ROBOT)
            self.disconnect_button = gui.add_button("Disconnect", icon=viser.Icon.PLUG_CONNECTED_X)
            self.stop_button = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP, color="orange")
            self.estop_button = gui.add_button("Emergency stop", icon=viser.Icon.ALERT_OCTAGON, color="red")
            self.recover_button = gui.add_button("Recover (release e-stop, clear, enable)",
                                                 icon=viser.Icon.REFRESH)
        self.plan_folder = gui.add_folder("Plan and dispatch", order=61)
        with self.plan_folder:
            self.preflight_button = gui.add_button("Pre-flight", icon=viser.Icon.CHECKLIST)
            self.preflight = gui.add_markdown(preflight_markdown(None))
            self.calibration = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="arm drawn into the camera image",
                                             format="jpeg", visible=False)
            self.dry_button = gui.add_button("Dry run", icon=viser.Icon.PLAYER_PLAY)
            self.token = gui.add_text("Dispatch token", "", visible=link.token is not None,
                                      hint="printed on the server's terminal (the app is reachable beyond loopback)")
            self.dispatch_button = gui.add_button("Dispatch…", icon=viser.Icon.SEND, color="green", disabled=True)
            self.message = gui.add_markdown("")
        self.calibration_views = CalibrationPanel(gui, link, self._say, on_setup=self._use_setup)
        self.connect_button.on_click(lambda _: self.connect())
        self.sim_button.on_click(lambda _: self._say(*self.link.start_simulator(self.client_id)))
        self.disconnect_button.on_click(lambda _: self._say(*self.link.disconnect(self.client_id)))
        self.stop_button.on_click(lambda _: self._say(*self.link.stop()))
        self.estop_button.on_click(lambda _: self._say(*self.link.emergency_stop()))
        self.recover_button.on_click(lambda _: self._say(*self.link.recover()))
        self.preflight_button.on_click(lambda _: self.run_preflight())
        self.dry_button.on_click(lambda _: self.dry_run())
        self.dispatch_button.on_click(lambda _: self.confirm())
        self._unsubscribe = link.subscribe(self._link_changed)
        self.update()

    # ---- actions ------------------------------------------------------------------------------

    def connect(self) -> bool:
        """Connect to the controller typed in the panel; this browser then holds the robot."""
        return self._say(*self.link.connect(self.client_id, self.host.value.strip(), int(self.dash_port.value),
                                            int(self.fb_port.value), kind=self.kind.value))

    def run_preflight(self) -> bool:
        """Plan the trial from the robot's joints and show the pre-flight; True if it passed."""
        try:
            prepared = self.link.prepare()
        except Exception as e:
            return self._say(False, f"pre-flight: {e}")
        self.update()
        return self._say(prepared.preflight.ok, "pre-flight passed" if prepared.preflight.ok else
                         "pre-flight failed: nothing can be sent until every check passes")

    def dry_run(self, fps: float = DRY_RUN_FPS, block: bool = False) -> bool:
        """Move this browser's ghost arm along the plan (press again to stop)."""
        if self._dry_thread is not None and self._dry_thread.is_alive():
            self._dry_stop.set()
            return self._say(True, "dry run stopped")
        prepared = self.link.prepared
        if prepared is None:
            if not self.run_preflight() and self.link.prepared is None:
                return False
            prepared = self.link.prepared
        times, _ = dry_run_frames(prepared, self.link.model, fps=fps)
        q_at = _interp_q(prepared.plan.t, prepared.plan.q, times)
        if self._dry is None:
            self._dry = RobotScene(self.scene, self.link.model, f"{self._prefix}/robot_dry", color=(120, 220, 140),
                                   opacity=0.6)
        self._dry_stop = threading.Event()

        def play(stop=self._dry_stop) -> None:
            t0 = time.monotonic()
            for k, t in enumerate(times):
                if stop.is_set():
                    return
                delay = t - (time.monotonic() - t0)
                if delay > 0:
                    stop.wait(delay)
                self._dry.show(q_at[k])

        if block:
            play()
            return True
        self._dry_thread = threading.Thread(target=play, daemon=True, name="emboalign-dry-run")
        self._dry_thread.start()
        return self._say(True, f"dry run: {times[-1]:.1f} s along the plan (green arm)")

    def confirm(self) -> bool:
        """Open the confirmation dialog listing what will be sent."""
        prepared = self.link.prepared
        if prepared is None or not prepared.preflight.ok:
            return self._say(False, "the pre-flight has not passed")
        if self.link.holder != self.client_id:
            return self._say(False, "this browser does not hold the robot")
        self.modal = self.gui.add_modal("Dispatch this trial to the robot?")
        with self.modal:
            self.gui.add_markdown(f"To **{self.link.host}** ({self.link.kind}):  \n"
                                  + "  \n".join(f"- {line}" for line in prepared.summary))
            self.send_button = self.gui.add_button("Send to the robot", color="green", icon=viser.Icon.SEND)
            self.cancel_button = self.gui.add_button("Cancel")
        self.send_button.on_click(lambda _: self.send())
        self.cancel_button.on_click(lambda _: self._close_modal())
        return True

    def send(self) -> bool:
        """Send the prepared trial (the confirmation dialog closes first)."""
        self._close_modal()
        return self._say(*self.link.dispatch(self.client_id, self.token.value))

    def _close_modal(self) -> None:
        if self.modal is not None:
            self.modal.close()
            self.modal = None

    def _use_setup(self, setup) -> tuple[bool, str]:
        """Use a loaded robot config (tool, base, joint limits) for the next pre-flight."""
        self.link.use_setup(setup)
        return True, ("its tool, base and joint limits are used by the next pre-flight" if setup.base_given else
                      "its tool and joint limits are used by the next pre-flight")

    def _say(self, ok: bool, text: str) -> bool:
        self.message.content = ("" if ok else "⚠ ") + text
        if not ok:
            self._notify_user(text)
        self.update()
        return ok

    # ---- redraw -------------------------------------------------------------------------------

    def _link_changed(self, kind: str) -> None:
        if kind == "status":
            now = time.monotonic()
            if now - self._last_status < 0.25:  # live state at most 4 redraws a second per browser
                return
            self._last_status = now
        rec = self.link.last_record
        if kind == "dispatch" and rec is not None and rec is not self._shown_record:  # a dispatch ended
            self._shown_record = rec
            self.message.content = (f"{'✓' if rec.outcome == 'completed' else '⚠'} dispatch {rec.outcome}: {rec.reason}"
                                    " · stored as a new Execute version")
        self.update()

    def update(self) -> None:
        """Redraw the status and enable only the buttons this browser may press now."""
        st = self.link.status()
        self.status.content = status_markdown(st, self.client_id)
        mine = st.holder == self.client_id
        free = st.holder is None
        self.connect_button.disabled = st.connected
        self.sim_button.disabled = st.connected
        self.disconnect_button.disabled = not (st.connected and mine)
        for b in (self.stop_button, self.estop_button, self.recover_button):
            b.visible = st.connected
        prepared = self.link.prepared
        self.preflight.content = preflight_markdown(prepared)
        self.dispatch_button.disabled = not (st.connected and mine and prepared is not None
                                             and prepared.preflight.ok and not st.dispatching)
        self.dispatch_button.label = "Dispatch…" if free or mine else "Dispatch… (another browser holds the robot)"
        self.calibration_views.update()
        obs = self.state.output("observation")
        if obs is not None and prepared is not None:
            q = self.link.current_q()
            q = prepared.q_start if q is None else q
            self.calibration.image = project_robot(obs.rgb, obs.camera, self.link.model, q)
            self.calibration.visible = True

    def remove(self) -> None:
        """Stop a dry run and take the tab and its scene objects off the page."""
        self._unsubscribe()
        self._dry_stop.set()
        self._close_modal()
        if self._dry is not None:
            self._dry.remove()
        self.folder.remove()
        self.plan_folder.remove()
        self.calibration_views.remove()


class LiveRobot:
    """The arm in the shared scene, following the link's feedback (hidden while not connected)."""

    def __init__(self, server: viser.ViserServer, link: RobotLink) -> None:
        self.link = link
        self.robot: RobotScene | None = None
        self._server = server
        self._object = None  # (follower, frame handle, T_world_obj at the start) of the carried object
        self._unsubscribe = link.subscribe(self._changed)

    def _follow_object(self) -> None:
        """Move the grasped object's points with the object pose the simulated tabletop reports."""
        f = self.link.follower
        if f is None:
            return
        if self._object is None or self._object[0] is not f:
            st = self.link._state()
            if st is None or st.output("observation") is None:
                return
            pts, grasped = scene_cloud(st.output("observation"), f.object_name)
            if self._object is not None:
                self._object[1].remove()
            T0 = f.pose()
            frame = self._server.scene.add_frame("/robot/live_object", show_axes=False)
            local = (pts[grasped] - T0[:3, 3]) @ T0[:3, :3]  # the object's points in its own frame
            self._server.scene.add_point_cloud("/robot/live_object/points", local.astype(np.float32),
                                               colors=(255, 170, 0), point_size=0.004)
            self._object = (f, frame, T0)
        T = f.pose()
        self._object[1].wxyz = tuple(matrix_to_quat_wxyz(T[:3, :3]))
        self._object[1].position = tuple(T[:3, 3])

    def _changed(self, kind: str) -> None:
        self._follow_object()
        q = self.link.current_q()
        if q is None:
            if self.robot is not None:
                self.robot.set_visible(False)
            return
        if self.robot is None:
            self.robot = RobotScene(self._server.scene, self.link.model, "/robot/live")
        self.robot.set_visible(True)
        if self.robot.q is None or np.abs(self.robot.q - q).max() > 1e-4:
            self.robot.show(q)

    def remove(self) -> None:
        """Take the live arm and the grasped object off the scene."""
        self._unsubscribe()
        if self.robot is not None:
            self.robot.remove()
        if self._object is not None:
            self._object[1].remove()


def _interp_q(t: np.ndarray, q: np.ndarray, times: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(times, t, q[:, j]) for j in range(q.shape[1])], 1)
