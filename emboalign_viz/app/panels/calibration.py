"""The Robot tab's calibration part: capture hand-eye views from the connected controller, and load a
robot config (tool, base, joint limits).

"Capture calibration view" asks the controller for its flange pose (GetPose, mm and degrees, and
GetAngle) and appends it to the calibration folder's poses.json (`pipeline.robot.calibration.poses`).
When the panel has an image source (a camera, or the simulated tabletop's renderer in tests), the
image is saved next to it under the name the entry gives; otherwise the entry names the file the
camera image should be saved as. `emboalign-viz calibrate --images FOLDER ...` then solves it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import viser

from emboalign_viz.app.robot_link import RobotLink
from pipeline.robot.calibration.poses import POSES_FILE, append_view, read_poses
from pipeline.robot.frames import dobot_pose_to_T
from pipeline.robot.setup import RobotSetup, load_robot_setup

# An image source gets the flange pose T_base_flange (4, 4) m of the capture and returns a BGR image or None.
ImageSource = Callable[[np.ndarray], "np.ndarray | None"]
DEFAULT_FOLDER = "calibration"


class CalibrationPanel:
    """One browser's calibration controls, composed inside the Robot tab.

    Args:
        gui: this client's GUI; link: the app's `RobotLink`.
        say: the tab's message line, `say(ok, text) -> ok`.
        folder: the calibration folder shown first (default ./calibration).
        image_source: returns the camera image at a capture, or None (no camera attached to the app).
        on_setup: called with a loaded `RobotSetup` (the Robot tab applies it to its next pre-flight).
    """

    def __init__(self, gui: viser.GuiApi, link: RobotLink, say: Callable[[bool, str], bool], *,
                 folder: str | Path = DEFAULT_FOLDER, image_source: ImageSource | None = None,
                 on_setup: Callable[[RobotSetup], tuple[bool, str]] | None = None, order: int = 62) -> None:
        self.link = link
        self._say = say
        self.image_source = image_source
        self._on_setup = on_setup
        self.setup: RobotSetup | None = None
        self.folder_handle = gui.add_folder("Calibration and robot setup", order=order, expand_by_default=False)
        with self.folder_handle:
            self.folder = gui.add_text("Calibration folder", str(folder),
                                       hint="poses.json and the images go here; then run emboalign-viz calibrate")
            self.capture_button = gui.add_button("Capture calibration view", icon=viser.Icon.CAMERA)
            self.views = gui.add_markdown("")
            self.config = gui.add_text("Robot config", "", hint="a .toml or .json robot config: tool, base, "
                                                                "joint limits (docs/robot.md)")
            self.load_button = gui.add_button("Load robot config", icon=viser.Icon.FILE_IMPORT)
            self.setup_text = gui.add_markdown("_robot setup: defaults (tabletop gripper, world = robot base)_")
        self.capture_button.on_click(lambda _: self.capture())
        self.load_button.on_click(lambda _: self.load_setup())
        self.folder.on_update(lambda _: self.redraw_views())
        self.update()
        self.redraw_views()

    def capture(self) -> bool:
        """Store the controller's current pose (and the image, when there is a source) as one more view."""
        client = self.link.client
        if client is None:
            return self._say(False, "calibration: connect to a controller first")
        if self.link.dispatching:
            return self._say(False, "calibration: not while a dispatch is running")
        try:
            pose = np.asarray(client.call("get_pose"), dtype=np.float64)
            q_deg = np.asarray(client.call("get_angle"), dtype=np.float64)
        except Exception as e:  # whatever the link raises is shown in the tab, never raised into viser
            return self._say(False, f"calibration: GetPose failed: {e}")
        folder = Path(self.folder.value.strip() or DEFAULT_FOLDER)
        image = None
        if self.image_source is not None:
            image = self.image_source(dobot_pose_to_T(pose))
        try:
            n = self._count(folder)
            name = f"view_{n:03d}.png"
            if image is not None:
                folder.mkdir(parents=True, exist_ok=True)
                if not cv2.imwrite(str(folder / name), image):
                    return self._say(False, f"calibration: could not write {folder / name}")
            append_view(folder, pose, image=name, q_deg=q_deg)
        except (OSError, ValueError) as e:
            return self._say(False, f"calibration: {e}")
        self.redraw_views()
        saved = f"image saved as {name}" if image is not None else f"save the camera image as {folder / name}"
        return self._say(True, f"calibration view {n + 1} captured at ({pose[0]:.1f}, {pose[1]:.1f}, {pose[2]:.1f}) "
                               f"mm, ({pose[3]:.1f}, {pose[4]:.1f}, {pose[5]:.1f}) deg; {saved}")

    def load_setup(self) -> bool:
        """Read the robot config named in the panel and hand it to the tab."""
        path = self.config.value.strip()
        if not path:
            return self._say(False, "robot config: type the path of a .toml or .json file")
        try:
            setup = load_robot_setup(path)
        except ValueError as e:
            return self._say(False, f"robot config: {e}")
        ok, why = self._on_setup(setup) if self._on_setup is not None else (False, "this tab cannot apply it")
        if ok:
            self.setup = setup
        self.setup_text.content = "  \n".join(["**robot setup**" + ("" if ok else f" (not applied: {why})")]
                                              + setup.describe())
        return self._say(ok, "robot config loaded: " + (why or "used by the next pre-flight") if ok
                         else f"robot config: {why}")

    @staticmethod
    def _count(folder: Path) -> int:
        path = folder / POSES_FILE
        return len(read_poses(path)[0]) if path.is_file() else 0

    def update(self) -> None:
        """Enable Capture only while connected (cheap: the Robot tab calls it on every status redraw)."""
        self.capture_button.disabled = self.link.client is None

    def redraw_views(self) -> None:
        """Show how many views the calibration folder holds."""
        folder = Path(self.folder.value.strip() or DEFAULT_FOLDER)
        try:
            n = self._count(folder)
        except ValueError as e:
            self.views.content = f"⚠ {e}"
            return
        self.views.content = (f"{n} view(s) in `{folder}`" + (
            f" · `emboalign-viz calibrate --images {folder} --board SPEC --intrinsics K`" if n >= 3 else
            " · capture at least 3 (10-20 with varied orientations is better)"))

    def remove(self) -> None:
        """Take the controls off the page."""
        self.folder_handle.remove()
