"""One browser's 3D overlays, by layer (`layers.LAYERS`), each toggled in that browser's "Layers" folder.

Under the browser's own subtree: the selected rollout's keypoint tracks with the end-effector stand-in
path the constraints were scored on, a mark in the constraint's colour at every timestep where one is
violated, the other lifted rollouts' tracks (off by default), xi0 and xi* with frames along them, where
the keypoints and the gripper are at the current frame, and every label of the view, placed so that
none covers another (`labels.SceneLabels`). The observation's point cloud is one node for every browser
(`scene.SharedScene`); its checkbox shows and hides it for all of them.
"""

from __future__ import annotations

import threading

import numpy as np
import viser

from emboalign_viz.app.panels.labels import PRIORITY, SceneLabels, ViewCamera
from emboalign_viz.app.panels.layers import (OTHERS_RGB, TRACKS_RGB, XI0_RGB, XI_OPT_RGB, LayersPanel,
                                             legend_markdown, mark_points, violation_marks)
from emboalign_viz.app.panels.scene import GRIPPER_SIZE, _wxyz_pos, gripper_segments
from emboalign_viz.app.state import AppState
from pipeline.core.geometry import matrix_to_quat_wxyz
from pipeline.core.types import Trajectory
from pipeline.selection.eq5 import rollout_end_effector

MARK_SIZE = 0.008  # metres: a violation mark's diameter, and the step between marks stacked at one t
NOW_OK_RGB = TRACKS_RGB
NOW_BAD_RGB = (255, 30, 30)


def _segments(xyz: np.ndarray) -> np.ndarray:
    """(T, K, 3) tracks -> (S, 2, 3) float32 segments between consecutive finite points."""
    xyz = np.asarray(xyz, dtype=np.float64)
    seg = np.stack([xyz[:-1], xyz[1:]], axis=2).reshape(-1, 2, 3)
    return seg[np.isfinite(seg).all(axis=(1, 2))].astype(np.float32)


class ClientScene:
    """One browser's overlays and its "Layers" folder.

    Args:
        scene: this browser's scene API (everything is drawn under `prefix`).
        state: the app store.
        client_id: whose selection and frame this is.
        prefix: the browser's scene subtree.
        gui: the browser's GUI API (for the Layers folder).
        target: the `viser.ClientHandle` (or, with no browser, the `viser.ViserServer`) whose camera
            the labels are placed for.
        shared: the app's `SharedScene` (its point cloud is the shared layer), or None.
    """

    def __init__(self, scene: viser.SceneApi, state: AppState, client_id: int, prefix: str, *,
                 gui: viser.GuiApi, target, shared=None) -> None:
        self.scene = scene
        self.state = state
        self.client_id = client_id
        self.prefix = prefix
        self.shared = shared
        self._lock = threading.RLock()
        self.layers = LayersPanel(gui, order=6, on_shared=self._shared_toggled)
        if shared is not None:
            self.layers.sync("cloud", shared.cloud_visible)
        self.labels = SceneLabels(scene, prefix, lambda: ViewCamera.of(target))
        if isinstance(target, viser.ClientHandle):
            target.camera.on_update(lambda _cam: self.labels.camera_moved())
        self.layers.on_change(lambda _key: self.update())
        self.tracks = self.ee_path = self.marks = self.others = self.now = None
        self.gripper = self.gripper_frame = None
        self.plan: dict[str, dict[str, object]] = {"xi0": {}, "xi_opt": {}}
        self._plan_drawn: dict[str, int] = {}
        self._rollout: int | None = None
        self.mark_list: tuple = ()
        self._unsubscribe = state.subscribe(self._store_changed)

    # ---- store -> scene -------------------------------------------------------------------------

    def _store_changed(self, kind: str) -> None:
        if kind == "layers" and self.shared is not None:  # a browser toggled a shared layer
            self.layers.sync("cloud", self.shared.cloud_visible)

    def _shared_toggled(self, key: str, value: bool) -> None:
        if key == "cloud" and self.shared is not None:
            self.shared.set_cloud_visible(value)
            self.state.changed("layers")

    def update(self) -> None:
        """The selection, the session data or a layer changed: redraw every layer, the labels, the legend."""
        with self._lock:
            shown = self.layers.states()
            i = self.state.selected_rollout(self.client_id)
            lifted = self.state.trial.outputs.get("depth")
            tr3 = None if lifted is None or i is None else lifted.get(i)
            self._rollout = i if tr3 is not None else None
            prog = self.state.trial.program
            names = prog.names if prog is not None else ()
            sel = self.state.output("selection")
            cost = None if sel is None or tr3 is None else sel.cost(i)
            # The timesteps of the cost's violations: what the decision table and the rollout's frame name.
            self.mark_list = violation_marks(cost, names)
            self._draw_rollout(tr3, shown)
            self._draw_others(lifted, i, shown["others"])
            for key, color in (("xi0", XI0_RGB), ("xi_opt", XI_OPT_RGB)):
                self._draw_plan(key, self._plan_output(key), color, shown[key])
            self._label_keypoints(shown["kp_labels"])
            self.layers.legend.content = legend_markdown(names, self.mark_list, i, shown, lifted=tr3 is not None,
                                                         scored=cost is not None)
            self.redraw_frame()
            self.labels.place()

    def _draw_rollout(self, tr3, shown: dict[str, bool]) -> None:
        """The selected rollout's tracks, its end-effector stand-in path and the violation marks on it."""
        if tr3 is None or not shown["tracks"]:
            self._hide(self.tracks, self.ee_path)
        if tr3 is None or not shown["marks"]:
            self._hide(self.marks)
        if tr3 is None:
            return
        xyz = np.asarray(tr3.xyz, dtype=np.float64)
        ee = self._stand_in(xyz)
        if shown["tracks"]:
            seg, ee_seg = _segments(xyz), _segments(ee[:, None, :])
            if len(seg):
                self.tracks = self.scene.add_line_segments(f"{self.prefix}/tracks", points=seg, colors=TRACKS_RGB,
                                                           thickness=1.5, thickness_units="screen")
            else:
                self._hide(self.tracks)
            if len(ee_seg):
                self.ee_path = self.scene.add_line_segments(f"{self.prefix}/ee_path", points=ee_seg,
                                                            colors=TRACKS_RGB, thickness=4.0,
                                                            thickness_units="screen")
            else:
                self._hide(self.ee_path)
        if shown["marks"]:
            pts, cols = mark_points(self.mark_list, ee, MARK_SIZE)
            if len(pts):
                self.marks = self.scene.add_point_cloud(f"{self.prefix}/violations", points=pts, colors=cols,
                                                        point_size=MARK_SIZE, point_shape="circle",
                                                        precision="float32")
            else:
                self._hide(self.marks)

    def _stand_in(self, xyz: np.ndarray) -> np.ndarray:
        """(T, 3) the end-effector stand-in selection scored this rollout with (`rollout_end_effector`)."""
        prog = self.state.trial.program
        kp = self.state.trial.outputs.get("keypoints")
        ids = kp.instance_ids if kp is not None and len(kp.instance_ids) == xyz.shape[1] else None
        g = prog.grasp_keypoint if prog is not None else None
        if g is not None and not 0 <= g < xyz.shape[1]:
            g = None
        return rollout_end_effector(xyz, g, ids)

    def _draw_others(self, lifted, selected: int | None, shown: bool) -> None:
        segs = []
        if shown and lifted is not None:
            segs = [_segments(tr.xyz) for tr in lifted.tracks if tr.rollout != selected]
        seg = np.concatenate(segs) if segs else np.zeros((0, 2, 3), np.float32)
        if not len(seg):
            self._hide(self.others)
            return
        self.others = self.scene.add_line_segments(f"{self.prefix}/other_tracks", points=seg, colors=OTHERS_RGB,
                                                   thickness=1.5, thickness_units="screen")

    def _plan_output(self, key: str) -> Trajectory | None:
        if key == "xi0":
            return self.state.output("retarget")
        opt = self.state.output("optimize")
        return None if opt is None else opt.trajectory

    def _draw_plan(self, key: str, traj: Trajectory | None, color: tuple[int, int, int], shown: bool) -> None:
        """xi0 or xi*: a line with frames along it and its label at the end (drawn once per output)."""
        handles = self.plan[key]
        if traj is None or not shown:
            self._hide(*handles.values())
            self.labels.clear(key)
            if traj is None:
                self._plan_drawn.pop(key, None)
            return
        T = np.asarray(traj.T_world_ee)
        pos = T[:, :3, 3]
        if self._plan_drawn.get(key) != id(traj):
            name = f"{self.prefix}/{key}"
            handles["line"] = self.scene.add_spline_catmull_rom(f"{name}/line", points=pos, color=color,
                                                                thickness=3.0, thickness_units="screen")
            sub = T[::max(1, len(T) // 8)]
            wxyzs = np.stack([matrix_to_quat_wxyz(m[:3, :3]) for m in sub])
            handles["frames"] = self.scene.add_batched_axes(f"{name}/frames", batched_wxyzs=wxyzs,
                                                            batched_positions=sub[:, :3, 3], axes_length=0.025,
                                                            axes_radius=0.0015)
            self._plan_drawn[key] = id(traj)
        for h in handles.values():
            h.visible = True
        self.labels.set(key, "xi0" if key == "xi0" else "xi*", pos[-1], PRIORITY[key])

    def _label_keypoints(self, shown: bool) -> None:
        self.labels.clear_prefix("kp")
        kp = self.state.output("keypoints")
        if not shown or kp is None:
            return
        for k in range(kp.count):
            if np.isfinite(kp.xyz[k]).all():
                self.labels.set(f"kp{k}", str(k), kp.xyz[k], PRIORITY["kp"] + k / 1000.0)

    # ---- per frame ------------------------------------------------------------------------------

    def redraw_frame(self) -> None:
        """Move the frame-following overlays to the client's current frame."""
        with self._lock:
            t = self.state.client(self.client_id).frame
            shown = self.layers.states()
            lifted = self.state.trial.outputs.get("depth")
            tr3 = None if lifted is None or self._rollout is None else lifted.get(self._rollout)
            if tr3 is not None and shown["tracks"]:
                tt = int(np.clip(t, 0, tr3.xyz.shape[0] - 1))
                p = np.asarray(tr3.xyz[tt], dtype=np.float32)
                p = p[np.isfinite(p).all(axis=1)]
                color = NOW_BAD_RGB if any(m.t == tt for m in self.mark_list) else NOW_OK_RGB
                if self.now is None:
                    self.now = self.scene.add_point_cloud(f"{self.prefix}/now", points=p, colors=color,
                                                          point_size=0.010, point_shape="circle",
                                                          precision="float32")
                else:
                    self.now.points = p
                    self.now.colors = np.tile(np.array(color, np.uint8), (len(p), 1))
                    self.now.visible = True
            else:
                self._hide(self.now)
            self._move_gripper(t, shown)

    def _move_gripper(self, t: int, shown: dict[str, bool]) -> None:
        opt = self._plan_output("xi_opt")
        traj, key = (opt, "xi_opt") if opt is not None else (self._plan_output("xi0"), "xi0")
        if traj is None or not shown[key]:
            self._hide(self.gripper, self.gripper_frame)
            return
        T = np.asarray(traj.T_world_ee)
        tt = int(np.clip(t, 0, len(T) - 1))
        grasp = self.state.output("grasp")
        width = max(grasp.width, 0.02) if grasp is not None else GRIPPER_SIZE[0]
        seg = gripper_segments(T[tt], width)
        wxyz, pos = _wxyz_pos(T[tt])
        color = XI_OPT_RGB if key == "xi_opt" else XI0_RGB  # the gripper takes the colour of the path it follows
        if self.gripper is None:
            self.gripper = self.scene.add_line_segments(f"{self.prefix}/gripper", points=seg, colors=color,
                                                        thickness=4.0, thickness_units="screen")
            self.gripper_frame = self.scene.add_frame(f"{self.prefix}/gripper_frame", wxyz=tuple(wxyz),
                                                      position=tuple(pos), axes_length=0.04, axes_radius=0.002)
        else:
            self.gripper.points = seg
            self.gripper.colors = np.broadcast_to(np.array(color, np.uint8), seg.shape).copy()
            self.gripper_frame.wxyz = tuple(wxyz)
            self.gripper_frame.position = tuple(pos)
            self.gripper.visible = self.gripper_frame.visible = True

    # ---- helpers --------------------------------------------------------------------------------

    @staticmethod
    def _hide(*handles) -> None:
        for h in handles:
            if h is not None:
                h.visible = False

    def node_visible(self) -> dict[str, bool]:
        """Each overlay node this browser has, by name, and whether it is shown (what tests and benches read)."""
        nodes = [self.tracks, self.ee_path, self.marks, self.others, self.now, self.gripper,
                 *self.plan["xi0"].values(), *self.plan["xi_opt"].values(), *self.labels.handles.values()]
        return {h.name: bool(h.visible) for h in nodes if h is not None}

    def detach(self) -> None:
        """Stop listening to the store and to the camera, sending nothing (the browser has left)."""
        self._unsubscribe()
        self.labels.close()

    def remove(self) -> None:
        """Take this browser's scene objects, labels and Layers folder off the page."""
        self._unsubscribe()
        self.labels.remove()
        for h in (self.tracks, self.ee_path, self.marks, self.others, self.now, self.gripper, self.gripper_frame,
                  *self.plan["xi0"].values(), *self.plan["xi_opt"].values()):
            if h is not None:
                try:
                    h.remove()
                except Exception:
                    pass
        self.layers.remove()
