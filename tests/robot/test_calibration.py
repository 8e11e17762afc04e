"""Hand-eye calibration on perspective renders of a ChArUco board at known flange poses: the camera is
recovered within 2 mm / 0.2 degrees, eye-to-hand and eye-in-hand, and bad views are named and dropped."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from emboalign_viz.cli.calibrate import calibrate_folder
from emboalign_viz.cli.main import main
from pipeline.observation.files import read_extrinsics
from pipeline.robot.calibration import (
    BoardSpec,
    CalibrationConfig,
    calibrate,
    detect_view,
    parse_board_spec,
    read_poses,
    robot_world_hand_eye,
    solve,
    write_poses,
)
from pipeline.robot.calibration.handeye import closed_form
from pipeline.robot.calibration.render import synthetic_views
from pipeline.robot.frames import T_to_dobot_pose
from pipeline.robot.setup import RobotSetupError

SPEC = "squares_x=7,squares_y=5,square=0.03,marker=0.022,dict=DICT_5X5_100"
TOL_MM, TOL_DEG = 2.0, 0.2


def pose_error(T_a, T_b) -> tuple[float, float]:
    """(translation mm, rotation deg) between two poses."""
    d = np.linalg.inv(T_a) @ T_b
    return (float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1000),
            float(np.rad2deg(np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec()))))


def write_set(s, folder):
    """The synthetic set as a calibration folder: images, poses.json (GetPose mm/deg) and K.txt."""
    folder.mkdir(parents=True, exist_ok=True)
    for img, name in zip(s.images, s.names):
        cv2.imwrite(str(folder / name), img)
    write_poses(folder, s.names, s.T_base_flange)
    np.savetxt(folder / "K.txt", s.K)
    return folder


@pytest.fixture(scope="module", params=["eye-to-hand", "eye-in-hand"])
def rendered(request, tmp_path_factory):
    s = synthetic_views(request.param, 14, seed=3)
    return s, write_set(s, tmp_path_factory.mktemp(request.param))


def test_board_spec_parses_and_names_bad_fields():
    spec = parse_board_spec(SPEC)
    assert (spec.squares_x, spec.squares_y, spec.square_m, spec.marker_m) == (7, 5, 0.03, 0.022)
    assert parse_board_spec(spec.spec) == spec
    for text, field in [("squares_x=7,squares_y=5,square=30,marker=22", "square/marker"),
                        ("squares_x=7,squares_y=5,square=0.03", "marker"),
                        ("squares_x=7,squares_y=5,square=0.03,marker=0.022,dict=DICT_9X9_1", "dict"),
                        ("squares_x=7,squares_y=5,square=0.03,marker=0.022,colour=red", "colour"),
                        ("squares_x=30,squares_y=30,square=0.01,marker=0.007,dict=DICT_4X4_50", "dict")]:
        with pytest.raises(ValueError, match=f"--board: {field}"):
            parse_board_spec(text)


def test_calibration_recovers_the_camera_and_drops_the_bad_views(rendered, tmp_path):
    s, folder = rendered
    out = tmp_path / "out"
    lines = []
    summary = calibrate_folder(folder, SPEC, folder / "K.txt", mode=s.mode, out_dir=out, out=lines.append)
    X = np.array(summary["X"])
    truth = s.T_base_cam if s.mode == "eye-to-hand" else s.T_flange_cam
    mm, deg = pose_error(X, truth)
    print(f"{s.mode}: {mm:.3f} mm, {deg:.4f} deg; kept {summary['kept']}, dropped {summary['dropped']}")
    assert mm < TOL_MM and deg < TOL_DEG
    views = {v["image"]: v for v in summary["views"]}
    assert summary["kept"] == 14 and summary["dropped"] == 2
    for name in s.bad:
        assert not views[name]["kept"] and views[name]["reason"]
        assert any(name in line and "NO" in line for line in lines)  # named in the printed table
    assert summary["reproj_rms_px"] < 0.5 and summary["residual_mm"]["max"] < 3.0
    report = json.loads((out / "calibration.json").read_text())
    assert report["kept"] == 14 and len(report["views"]) == 16
    if s.mode == "eye-to-hand":  # what `import --extrinsics` reads
        assert np.allclose(read_extrinsics(out / "T_base_cam.txt"), X, atol=1e-8)
    else:
        assert (out / "T_flange_cam.txt").is_file() and not (out / "T_base_cam.txt").exists()


def test_eye_in_hand_writes_the_scene_images_extrinsics(tmp_path):
    s = synthetic_views("eye-in-hand", 10, seed=5, bad=())
    folder = write_set(s, tmp_path / "views")
    A = s.T_base_flange[0]
    pose = ",".join(f"{v:.6f}" for v in T_to_dobot_pose(A))
    summary = calibrate_folder(folder, SPEC, folder / "K.txt", mode="eye-in-hand", out_dir=tmp_path / "out",
                               scene_pose=pose, out=lambda _: None)
    T = read_extrinsics(summary["files"]["T_base_cam"])
    mm, deg = pose_error(T, A @ s.T_flange_cam)
    assert mm < TOL_MM + 0.1 and deg < TOL_DEG


def test_a_view_with_a_wrong_pose_is_dropped_as_inconsistent(tmp_path):
    s = synthetic_views("eye-to-hand", 12, seed=7, bad=())
    folder = write_set(s, tmp_path / "views")
    entries, _ = read_poses(folder / "poses.json")
    wrong = list(entries)
    T = wrong[4].T_base_flange.copy()
    T[:3, 3] += [0.02, 0.0, -0.01]  # the pose recorded for another moment
    wrong[4] = type(wrong[4])(wrong[4].image, T)
    r = calibrate(folder, wrong, BoardSpec(), s.K, mode="eye-to-hand")
    assert [v.image for v in r.dropped] == [s.names[4]] and "inconsistent" in r.dropped[0].reason
    mm, deg = pose_error(r.X, s.T_base_cam)
    assert mm < TOL_MM and deg < TOL_DEG


def test_refinement_beats_or_matches_the_closed_forms():
    s = synthetic_views("eye-to-hand", 10, seed=11, bad=())
    dets = [detect_view(img, s.spec, s.K) for img in s.images]
    assert all(d.ok for d in dets)
    B = np.array([d.T_cam_board for d in dets])
    X_cf, _ = closed_form("eye-to-hand", s.T_base_flange, B, "tsai")
    X_rw, Y_rw = robot_world_hand_eye("eye-to-hand", s.T_base_flange, B)
    sol = solve("eye-to-hand", s.T_base_flange, B, [d.obj_points for d in dets], [d.img_points for d in dets], s.K)
    for X in (X_cf, X_rw, sol.X):
        assert pose_error(X, s.T_base_cam)[0] < 3.0
    assert pose_error(Y_rw, s.T_flange_board)[0] < 3.0
    assert pose_error(sol.X, s.T_base_cam)[0] <= pose_error(sol.closed_form_X, s.T_base_cam)[0] + 0.2


def test_too_few_views_fail_with_every_reason(tmp_path):
    s = synthetic_views("eye-to-hand", 2, seed=1)
    folder = write_set(s, tmp_path / "views")
    with pytest.raises(ValueError, match=r"only 2 usable views of 4.*view_002_out-of-frame.png: .*view_003_motion"):
        calibrate(folder, read_poses(folder / "poses.json")[0], BoardSpec(), s.K, config=CalibrationConfig())


def test_poses_file_errors_name_the_view_and_field(tmp_path):
    p = tmp_path / "poses.json"
    p.write_text(json.dumps({"views": [{"image": "a.png", "pose": [1, 2, 3, 0, 0, 0]},
                                       {"image": "b.png", "pose": [1, 2, 3]}]}))
    with pytest.raises(RobotSetupError, match=r"poses.json: views\[1\].pose: expected 6 finite numbers"):
        read_poses(p)
    p.write_text(json.dumps([{"image": "a.png", "T_base_flange": [[1, 0, 0, 300], [0, 1, 0, 0], [0, 0, 1, 0],
                                                                 [0, 0, 0, 1]]}]))
    with pytest.raises(RobotSetupError, match=r"views\[0\].T_base_flange: the translation is 300 m"):
        read_poses(p)
    p.write_text(json.dumps({"views": [{"image": "a.png"}]}))
    with pytest.raises(RobotSetupError, match=r"views\[0\]: expected exactly one of pose"):
        read_poses(p)


def test_cli_calibrate_exit_codes(rendered, tmp_path, capsys):
    s, folder = rendered
    if s.mode != "eye-to-hand":
        pytest.skip("one mode is enough for the command line")
    assert main(["calibrate", "--images", str(folder), "--board", SPEC, "--intrinsics", str(folder / "K.txt"),
                 "--out", str(tmp_path / "o"), "--json"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["kept"] == 14 and (tmp_path / "o" / "T_base_cam.txt").is_file()
    assert main(["calibrate", "--images", str(folder), "--board", "squares_x=7", "--intrinsics",
                 str(folder / "K.txt")]) == 2
    assert "--board: squares_y" in capsys.readouterr().err
    assert main(["calibrate", "--board", SPEC, "--board-image", str(tmp_path / "board.png")]) == 0
    assert cv2.imread(str(tmp_path / "board.png")) is not None
