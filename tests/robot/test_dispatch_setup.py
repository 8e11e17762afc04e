"""`dispatch` with a robot setup: --tool-offset, --T-world-base, --robot-config (joint limits) and
--T-base-cam for a camera-framed session."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from emboalign_viz.cli.main import main
from emboalign_viz.cli.robot import session_base
from pipeline.core.config import PipelineConfig
from pipeline.robot.frames import pose_m_deg_to_T
from pipeline.robot.setup import RobotSetup, load_robot_setup


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    """A stored embedded session run up to execute (stack, seed 9, N = 6, T = 24)."""
    from emboalign_viz.runner import run_headless

    cfg = PipelineConfig(task="stack", seed=9, n_rollouts=6, n_frames=24)
    return run_headless(cfg, store=tmp_path_factory.mktemp("store"), rerun=False)["session"]


def last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_preflight_uses_the_tool_and_base_of_the_flags(session_dir, sim, capsys):
    assert main(["dispatch", session_dir, "--host", sim.host, "--json"]) == 0
    plain = last_json(capsys)
    assert plain["preflight"]["ok"] and plain["calibration"] == "session extrinsics"
    assert main(["dispatch", session_dir, "--host", sim.host, "--tool-offset", "0,0,0.186",
                 "--T-world-base", "0.01,0,0", "--json"]) in (0, 1)
    res = last_json(capsys)
    assert any("(0.0, 0.0, 186.0) mm" in line for line in res["setup"])
    assert any(line.startswith("base T_world_base: (10.0, 0.0, 0.0) mm") for line in res["setup"])
    assert res["summary"] != plain["summary"]  # another tool and base: another joint plan


def test_configured_joint_limits_refuse_a_plan_outside_them(session_dir, sim, tmp_path, capsys):
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[joint_limits]\nmin_deg = [-1, -180, -156, -360, -360, -360]\n"
                   "max_deg = [1, 180, 156, 360, 360, 360]\n")
    assert main(["dispatch", session_dir, "--host", sim.host, "--robot-config", str(cfg), "--json"]) == 1
    res = last_json(capsys)
    failed = [c for c in res["preflight"]["checks"] if not c["ok"]]
    assert failed and {c["name"] for c in failed} & {"ik", "setup-joint-limits"}


def test_bad_setup_flags_exit_2_naming_the_flag(session_dir, sim, tmp_path, capsys):
    assert main(["dispatch", session_dir, "--host", sim.host, "--tool-offset", "0,0,166"]) == 2
    assert "--tool-offset: value:" in capsys.readouterr().err
    t = tmp_path / "T_base_cam.txt"
    np.savetxt(t, np.eye(4))
    assert main(["dispatch", session_dir, "--host", sim.host, "--T-base-cam", str(t)]) == 2
    assert "camera-framed" in capsys.readouterr().err


def test_a_camera_framed_session_is_placed_by_its_calibration():
    framed = SimpleNamespace(manifest={"camera_framed": True}, path=Path("s"))
    trial = SimpleNamespace(world=None, outputs={})
    T_base_cam = pose_m_deg_to_T([0.8, 0.1, 0.5, -120, 0, 90])
    T_world_base, calibrated, why = session_base(framed, trial, RobotSetup(), T_base_cam)
    assert calibrated and "T_base_cam" in why
    assert np.allclose(T_world_base @ T_base_cam, np.eye(4))  # world = the camera
    T_world_base, calibrated, _ = session_base(framed, trial, load_robot_setup(T_world_base="0.1,0,0"))
    assert calibrated and np.allclose(T_world_base[:3, 3], [0.1, 0, 0])
    _, calibrated, why = session_base(framed, trial, RobotSetup())
    assert not calibrated and why == "none"
    with pytest.raises(ValueError, match="camera-framed"):
        session_base(SimpleNamespace(manifest={}, path=Path("s")), SimpleNamespace(world=object(), outputs={}),
                     RobotSetup(), T_base_cam)
