"""The Robot tab's "Capture calibration view" on the simulated controller: each capture stores GetPose
(and the rendered image of a board on the flange, seen by a fixed camera) in the calibration folder,
and `calibrate` on that folder recovers the camera. Also the robot config loaded in the tab."""

from __future__ import annotations

import numpy as np
import pytest
import viser

from emboalign_viz.app.panels.calibration import CalibrationPanel
from emboalign_viz.app.robot_link import RobotLink
from emboalign_viz.cli.calibrate import calibrate_folder
from pipeline.robot.calibration import BoardSpec, read_poses
from pipeline.robot.calibration.render import _board_in_camera, look_at, render_board
from pipeline.robot.model import Nova2Model
from pipeline.robot.simulator import HOME_Q_RAD

from .test_calibration import SPEC, pose_error


@pytest.fixture
def gui():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server.gui
    server.stop()


@pytest.fixture
def link():
    lk = RobotLink(lambda: None)
    yield lk
    lk.close()


def test_capture_views_from_the_simulated_controller_then_calibrate(gui, link, sim, tmp_path):
    spec, size = BoardSpec(), (1280, 960)
    K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 479.5], [0, 0, 1]])
    T_base_cam = look_at((0.85, 0.05, 0.55), (0.25, -0.05, 0.25))
    T_flange_board = np.eye(4)
    T_flange_board[:3, :3] = np.diag([1.0, -1.0, -1.0])  # the board faces away from the flange
    T_flange_board[:3, 3] = T_flange_board[:3, :3] @ -np.array([0.105, 0.075, 0.0]) + [0, 0, 0.03]
    said = []

    def render(T_base_flange):
        return render_board(spec, K, np.linalg.inv(T_base_cam) @ T_base_flange @ T_flange_board, size,
                            seed=len(said))

    folder = tmp_path / "calib"
    panel = CalibrationPanel(gui, link, lambda ok, text: said.append((ok, text)) or ok, folder=folder,
                             image_source=render)
    assert panel.capture_button.disabled and not panel.capture()  # not connected
    assert "connect" in said[-1][1]
    ok, text = link.connect(1, sim.host)
    assert ok, text
    panel.update()
    assert not panel.capture_button.disabled
    flange = Nova2Model(T_flange_tcp=np.eye(4))
    rng = np.random.default_rng(4)
    q_seed, n = HOME_Q_RAD.copy(), 0
    while n < 8:  # board poses the fixed camera sees, reached by IK on the arm
        B = _board_in_camera(rng, spec, (0.5, 0.7), 0.05, 30.0)
        r = flange.ik(T_base_cam @ B @ np.linalg.inv(T_flange_board), q_seed)
        if not r.reachable:
            continue
        sim.set_joints(r.q)
        assert panel.capture(), said[-1]
        n += 1
    entries, frame = read_poses(folder / "poses.json")
    assert frame == "flange" and len(entries) == 8 and all((folder / e.image).is_file() for e in entries)
    assert all(e.q_deg is not None for e in entries)
    # GetPose is the flange pose the arm is at (the controller's own rounding only)
    assert pose_error(entries[-1].T_base_flange, flange.fk(sim.state_snapshot().q_rad))[0] < 0.01
    assert "8 view(s)" in panel.views.content
    np.savetxt(folder / "K.txt", K)
    summary = calibrate_folder(folder, SPEC, folder / "K.txt", out_dir=tmp_path / "out", out=lambda _: None)
    mm, deg = pose_error(np.array(summary["X"]), T_base_cam)
    assert summary["kept"] == 8 and mm < 2.0 and deg < 0.2


def test_the_tab_loads_a_robot_config(gui, link, tmp_path):
    used = []

    def on_setup(setup):
        used.append(setup)
        return (False, "no base in the tab") if setup.base_given else (True, "")

    said = []
    panel = CalibrationPanel(gui, link, lambda ok, text: said.append((ok, text)) or ok, on_setup=on_setup)
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[tool]\noffset = [0, 0, 0.2]\n")
    panel.config.value = str(cfg)
    assert panel.load_setup() and panel.setup is used[-1]
    assert "200.0) mm" in panel.setup_text.content
    cfg.write_text("[tool]\noffset = [0, 0, 200]\n")
    assert not panel.load_setup() and "tool.offset" in said[-1][1] and "metres" in said[-1][1]
    cfg.write_text("[base]\npose = [0.1, 0, 0]\n")
    assert not panel.load_setup() and "no base in the tab" in panel.setup_text.content
