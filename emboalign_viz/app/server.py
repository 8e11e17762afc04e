"""The viser app: one server, one store (`AppState`), panels composed per browser.

Every browser gets a `ClientView` built on its own `client.gui` / `client.scene`, so that each keeps
its own selected rollout, frame and playback; the session data (stage bar contents, the observation's
cloud, keypoints, grasp, trajectories) is the same for all. Callbacks change the store; the store
tells the views, which redraw.
"""

from __future__ import annotations

import shlex
import threading
import time
from pathlib import Path
from typing import Callable

import viser

from emboalign_viz.app.panels import ClientScene, RolloutsPanel, SharedScene, StageBar, TimeControls
from emboalign_viz.app.panels.annotate import AnnotatePanel, open_in_app
from emboalign_viz.app.panels.compare import ComparePanel
from emboalign_viz.app.panels.constraints import ConstraintsPanel
from emboalign_viz.app.panels.dispatch import DispatchPanel, LiveRobot
from emboalign_viz.app.panels.keypoints import KeypointsPanel
from emboalign_viz.app.panels.optimizer import OptimizerPanel
from emboalign_viz.app.panels.rollouts import rollout_rows
from emboalign_viz.app.panels.setup import SetupPanel
from emboalign_viz.app.picker import SessionPicker
from emboalign_viz.app.restore import scene_name
from emboalign_viz.app.robot_link import RobotLink
from emboalign_viz.app.setup_actions import SetupOptions
from emboalign_viz.app.state import AppState
from pipeline.core.types import STAGES

PLAYBACK_TICK_S = 1.0 / 30.0


def open_command(session_path: Path | str, rollout: int | None, frame: int | None) -> str:
    """The command that reopens a session at a rollout and frame (what "Copy link" gives)."""
    cmd = ["emboalign-viz", "open", str(session_path)]
    if rollout is not None:
        cmd += ["--rollout", str(rollout)]
    if frame is not None:
        cmd += ["--frame", str(frame)]
    return shlex.join(cmd)


class ClientView:
    """Every panel of one browser (or, in tests, of the server's own GUI as a stand-in client).

    Args:
        app: the app (its store, its URL).
        target: a `viser.ClientHandle`, or the `viser.ViserServer` itself (tests, no browser).
        client_id: the key of this view's `ClientState`.
    """

    def __init__(self, app: "App", target, client_id: int) -> None:
        self.app = app
        self.state = app.state
        self.client_id = client_id
        self.target = target
        self.client = target if isinstance(target, viser.ClientHandle) else None
        gui = target.gui
        cs = self.state.client(client_id)
        if app.initial_rollout is not None and cs.rollout is None:
            cs.rollout = app.initial_rollout
        self.session_folder = gui.add_folder("Session", order=1)
        with self.session_folder:
            self.header = gui.add_markdown("")
            self.rerun_text = gui.add_markdown("")
            self.link_button = gui.add_button("Copy link", icon=viser.Icon.LINK)
            self.link_text = gui.add_text("Link", "", visible=False)
            self.link_note = gui.add_markdown("", visible=False)
        self.link_button.on_click(lambda _: self.copy_link())
        self.time = TimeControls(gui, self.state, client_id, on_frame=self._frame_changed,
                                 on_rollout_step=self.step_rollout, on_next_stage=self._next_stage)
        self.stages = StageBar(gui, self.state, self.notify)
        self.scene = ClientScene(target.scene, self.state, client_id, prefix=f"/client{client_id}", gui=gui,
                                 target=target, shared=app.shared)
        # The rollouts and their evidence get a window of their own, docked left of the scene.
        self.side_panel = gui.add_panel()
        # An imported scene that still lacks input opens on Scene setup; otherwise that tab comes last.
        setup_first = any(self.state.trial.missing_input(s) for s in STAGES)
        if setup_first:
            self._add_setup_tab(gui, target, client_id)
        with self.side_panel.add_tab("Rollouts", viser.Icon.MOVIE):
            self.rollouts = RolloutsPanel(gui, self.state, client_id, on_select=self.select_rollout,
                                          notify=self.notify)
        with self.side_panel.add_tab("Keypoints", viser.Icon.POINT):
            self.keypoints = KeypointsPanel(gui, self.state, self.notify, scene=target.scene,
                                            prefix=f"/client{client_id}")
        with self.side_panel.add_tab("Annotate", viser.Icon.TAG):
            self.annotate = AnnotatePanel(gui, self.state, client_id, self.notify,
                                          open_session=lambda path: open_in_app(self.app, path), jump=self.jump_to)
        with self.side_panel.add_tab("Constraints", viser.Icon.MATH_FUNCTION):
            self.constraints = ConstraintsPanel(gui, self.state, client_id, self.notify)
        with self.side_panel.add_tab("Optimizer", viser.Icon.CHART_LINE):
            self.optimizer = OptimizerPanel(gui, target.scene, self.state, client_id, prefix=f"/client{client_id}",
                                            overlays=self.scene)
        with self.side_panel.add_tab("Compare", viser.Icon.GIT_COMPARE):
            self.compare = ComparePanel(gui, target.scene, self.state, client_id, prefix=f"/client{client_id}",
                                        notify=self.notify)
        with self.side_panel.add_tab("Robot", viser.Icon.ROBOT):
            self.robot = DispatchPanel(gui, target.scene, self.state, app.robot, client_id, self.notify,
                                       prefix=f"/client{client_id}")
        if not setup_first:
            self._add_setup_tab(gui, target, client_id)
        self.side_panel.dock_left()
        self.side_panel.set_width(480)
        self._lock = threading.RLock()
        self._unsubscribe = self.state.subscribe(self._store_changed)
        self.update_all()
        if app.initial_frame is not None:
            self.time.set_frame(app.initial_frame)

    def _add_setup_tab(self, gui, target, client_id: int) -> None:
        with self.side_panel.add_tab("Scene setup", viser.Icon.CHECKLIST):
            self.setup = SetupPanel(gui, self.state, self.notify, self.app.setup_options,
                                    fill_editor=lambda text: setattr(self.constraints.editor, "value", text),
                                    scene=target.scene, prefix=f"/client{client_id}")

    # ---- store -> panels ----------------------------------------------------------------------

    def _store_changed(self, kind: str) -> None:
        if kind == "stages":
            self.stages.update()
        elif kind == "outputs":
            self.update_all()
        elif kind == "costs":  # selection just ran: the constraints' costs first, the rest with "outputs"
            with self._lock:
                self.constraints.update()
            if self.client is not None:
                self.client.flush()  # send them now, ahead of the scene and gallery updates that follow
        elif kind == "annotations":
            self.annotate.update()
        elif kind == "program" and self.state.edit_results:
            self.constraints.edit_applied(self.state.edit_results[-1])
            with self._lock:
                self.setup.update()

    def update_all(self) -> None:
        """Redraw every panel of this browser from the store."""
        with self._lock:
            self.constraints.update()  # first: after an edit, the new costs are what the user waits for
            self.header.content = self.app.header_markdown()
            cmd = self.state.recording_command()
            self.rerun_text.content = (f"Rerun recording: `{cmd}`" if cmd else
                                       "_no Rerun recording for this session_")
            self.stages.update()
            self.time.update()
            self.rollouts.update()
            self.keypoints.update()
            self.setup.update()
            self.annotate.update()
            self.optimizer.update()
            self.scene.update()
            self.compare.update()

    # ---- user actions -------------------------------------------------------------------------

    def select_rollout(self, i: int) -> None:
        """Select rollout i for this browser: the gallery, the overlays and the scene follow."""
        with self._lock:
            self.state.client(self.client_id).rollout = int(i)
            self.rollouts.redraw_selection()
            self.annotate.follow_view()
            self.constraints.redraw_selection()
            self.scene.update()

    def step_rollout(self, d: int) -> None:
        """Select the rollout `d` places on in the gallery's order (wrapping around)."""
        rows = rollout_rows(self.state)
        if not rows:
            return
        order = [r.rollout for r in rows]
        cur = self.state.selected_rollout(self.client_id)
        j = order.index(cur) if cur in order else 0
        self.select_rollout(order[(j + d) % len(order)])

    def jump_to(self, rollout: int | None, frame: int | None) -> None:
        """Show `rollout` at `frame` in this browser (a bookmark's moment); None leaves that one; playback pauses."""
        with self._lock:
            if self.state.client(self.client_id).playing:
                self.time.toggle_play()
            if rollout is not None:
                self.select_rollout(rollout)
            if frame is not None:
                self.time.set_frame(frame)

    def _frame_changed(self, t: int) -> None:
        with self._lock:
            self.rollouts.redraw_frame()
            self.annotate.follow_view(frame_only=True)
            self.scene.redraw_frame()
            self.compare.redraw_frame()

    def _next_stage(self) -> None:
        self.stages.next_button.value = True

    def copy_link(self) -> str:
        """Show (and return) what reopens this session at this browser's rollout and frame.

        viser does not tell the server the page's address, so the link is a command line plus the
        server's URL (which shows the same session, at the default selection).
        """
        cs = self.state.client(self.client_id)
        path = self.state.session.path if self.state.session is not None else None
        rollout = self.state.selected_rollout(self.client_id)
        if path is None:
            text = self.app.url
            note = "_this session is not stored, so only the server URL can be shared_"
        else:
            text = open_command(path, rollout, cs.frame)
            note = (f"viser cannot read the page's address, so this is a command that reopens session "
                    f"`{path.name}` at rollout {rollout}, frame {cs.frame}. The running app: {self.app.url}")
        self.link_text.value = text
        self.link_text.visible = True
        self.link_note.content = note
        self.link_note.visible = True
        self.notify("link ready below: select and copy it")
        return text

    def notify(self, message: str) -> None:
        """A short notification in this browser (none for the server's own stand-in view)."""
        if self.client is not None:
            try:
                self.client.add_notification("EmboAlign", message, auto_close_seconds=4.0)
            except Exception:
                pass

    def remove(self) -> None:
        """Stop listening to the store and take every panel of this view off the page."""
        self._unsubscribe()
        for p in (self.time, self.stages, self.rollouts, self.keypoints, self.annotate, self.constraints,
                  self.optimizer, self.robot, self.scene, self.compare, self.setup):
            p.remove()
        self.session_folder.remove()
        self.side_panel.remove()


class App:
    """The server, the store and the views. Create with `build_app`; `close` stops everything.

    Args:
        server: the viser server (created once by the caller and passed in).
        state: the store of the open session (None: start with the session picker only).
        url: the address the server was printed at.
        picker: a function returning the `SessionStore` to offer in a session picker, or None.
        initial_rollout, initial_frame: where new browsers start (from `open --rollout --frame`).
        dispatch_token: what the Robot tab asks for before dispatching (None: not asked; the app
            sets one when it is bound beyond loopback).
        setup: the Scene setup tab's options (`--data-root`, SAM weights); None: from the environment.
    """

    def __init__(self, server: viser.ViserServer, state: AppState | None, *, url: str = "",
                 picker=None, initial_rollout: int | None = None, initial_frame: int | None = None,
                 dispatch_token: str | None = None, setup: SetupOptions | None = None) -> None:
        self.server = server
        self.setup_options = setup or SetupOptions.build()
        self.robot = RobotLink(lambda: self.state, token=dispatch_token)
        self.live_robot = LiveRobot(server, self.robot)
        self.state = state
        self.url = url
        self.initial_rollout = initial_rollout
        self.initial_frame = initial_frame
        self.views: dict[int, ClientView] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.shared: SharedScene | None = None
        self._unsubscribe: Callable[[], None] | None = None
        self.picker = None
        server.gui.configure_theme(control_width="large")
        if picker is not None:
            self.picker = SessionPicker(server, picker, self)
        if state is not None:
            self._attach(state)
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)
        self._ticker = threading.Thread(target=self._tick, name="emboalign-playback", daemon=True)
        self._ticker.start()

    def _attach(self, state: AppState) -> None:
        self.state = state
        self.shared = SharedScene(self.server, state)
        self.shared.update()
        self._unsubscribe = state.subscribe(lambda kind: self.shared.update() if kind == "outputs" else None)

    def open_state(self, state: AppState) -> None:
        """Replace the open session (the session picker calls this); every browser is rebuilt."""
        with self._lock:
            old = self.state
            for cid in list(self.views):
                self.views.pop(cid).remove()
            if self._unsubscribe is not None:
                self._unsubscribe()
            if self.shared is not None:
                self.server.scene.reset()
            self.initial_rollout = self.initial_frame = None
            self._attach(state)
            for client in self.server.get_clients().values():
                self.views[client.client_id] = ClientView(self, client, client.client_id)
        if old is not None:
            old.close()

    def header_markdown(self) -> str:
        """The open session's id, task, parameters and instruction, as shown above the panels."""
        st = self.state
        if st is None:
            return ""
        obs = st.output("observation")
        instr = obs.instruction if obs is not None else ""
        sid = st.session.session_id if st.session is not None else "(not stored)"
        cfg = st.trial.config
        params = f"N = {cfg.n_rollouts}, T = {cfg.n_frames}, eps = {cfg.eps:.4g}"
        if st.trial.world is None:  # an imported scene: its own name, never the embedded task's defaults
            where = scene_name(st.session) if st.session is not None else "imported scene"
            framed = ", camera-framed (no calibration)" if getattr(st.trial, "camera_framed", False) else ""
            return f"**{sid}**  \nscene **{where}** (imported{framed}), {params}  \n_{instr}_"
        return f"**{sid}**  \ntask **{cfg.task}**, seed {cfg.seed}, {params}  \n_{instr}_"

    def view_for_server(self) -> ClientView:
        """A view on the server's own GUI and scene, as client -1 (tests drive it without a browser)."""
        with self._lock:
            if -1 not in self.views:
                self.views[-1] = ClientView(self, self.server, -1)
            return self.views[-1]

    def _connected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            if self.state is None or client.client_id in self.views:
                return
            self.views[client.client_id] = ClientView(self, client, client.client_id)

    def _disconnected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            view = self.views.pop(client.client_id, None)
            if self.state is not None:
                self.state.drop_client(client.client_id)
        if view is not None:
            view._unsubscribe()
            view.scene.detach()
            view.robot.remove()
        self.robot.client_left(client.client_id)

    def _tick(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(PLAYBACK_TICK_S):
            now = time.monotonic()
            dt, last = now - last, now
            st = self.state
            if st is None:
                continue
            rs = st.output("rollouts")
            fps = rs.rollouts[0].fps if rs is not None and rs.count else 16.0
            for view in list(self.views.values()):
                try:
                    view.time.tick(dt, fps)
                except Exception:  # a client that just left; the next tick goes on
                    pass

    def close(self) -> None:
        """Stop playback, the worker and the server."""
        self._stop.set()
        self._ticker.join(timeout=2)
        self.robot.close()
        if self.state is not None:
            self.state.close()
        self.server.stop()


def serve(state: AppState | None, server: viser.ViserServer, *, url: str = "", picker=None,
          initial_rollout: int | None = None, initial_frame: int | None = None,
          dispatch_token: str | None = None, setup: SetupOptions | None = None) -> App:
    """Compose the app on an existing server and return it (the caller keeps the process alive)."""
    return App(server, state, url=url, picker=picker, initial_rollout=initial_rollout,
               initial_frame=initial_frame, dispatch_token=dispatch_token, setup=setup)
