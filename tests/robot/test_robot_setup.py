"""RobotSetup: tool, base and joint limits from a robot config file and flags, validated with errors that
name the file, the field and what was expected; the model and the pre-flight follow it."""

from __future__ import annotations

import dataclasses
import json
import pickle
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.robot.frames import T_to_pose_m_deg, pose_m_deg_to_T
from pipeline.robot.model import Q_MAX, Nova2Model
from pipeline.robot.plan import Check, Preflight
from pipeline.robot.setup import (
    RobotSetup,
    RobotSetupError,
    check_setup_limits,
    load_robot_setup,
)

TOML = """
robot = "nova2"
[tool]
offset = [0.0, 0.01, 0.2, 0.0, 0.0, 90.0]
[base]
pose = [0.1, -0.2, 0.0, 0.0, 0.0, 30.0]
[joint_limits]
min_deg = [-170, -120, -150, -360, -120, -360]
max_deg = [170, 120, 150, 360, 120, 360]
"""


def test_defaults_are_the_tabletop_gripper_and_the_arms_own_limits():
    s = load_robot_setup()
    assert np.allclose(s.T_flange_tcp[:3, 3], [0, 0, 0.166]) and np.allclose(s.T_world_base, np.eye(4))
    assert not s.base_given and not s.narrows_limits and s.source == "defaults"
    assert np.allclose(s.model().fk(np.zeros(6)), Nova2Model().fk(np.zeros(6)))
    with pytest.raises(ValueError):
        s.T_flange_tcp[0, 0] = 2.0  # frozen, arrays included


def test_toml_config_gives_tool_base_and_limits(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(TOML)
    s = load_robot_setup(path)
    assert np.allclose(T_to_pose_m_deg(s.T_flange_tcp), [0, 0.01, 0.2, 0, 0, 90], atol=1e-9)
    assert s.base_given and np.allclose(s.T_world_base, pose_m_deg_to_T([0.1, -0.2, 0, 0, 0, 30]))
    assert np.allclose(np.rad2deg(s.q_max), [170, 120, 150, 360, 120, 360]) and s.narrows_limits
    model = s.model()
    q = np.array([0.3, -0.4, 1.0, 0.2, 0.5, -0.1])
    assert np.allclose(model.fk(q), model.fk_flange(q) @ s.T_flange_tcp)
    assert np.allclose(model.q_max, s.q_max)
    # a target only reachable with J2 beyond the configured 120 deg: IK stays inside the limits
    r = model.ik(Nova2Model().fk_flange(np.array([0, 2.6, 0, 0, 0, 0])) @ s.T_flange_tcp, np.zeros(6))
    assert np.all(r.q <= s.q_max + 1e-9) and np.all(r.q >= s.q_min - 1e-9)
    # the same setup as JSON, and to_config round-trips
    back = tmp_path / "robot.json"
    back.write_text(json.dumps(s.to_config()))
    s2 = load_robot_setup(back)
    assert np.allclose(s2.T_flange_tcp, s.T_flange_tcp) and np.allclose(s2.T_world_base, s.T_world_base)
    assert np.allclose(s2.q_min, s.q_min)


def test_flags_win_over_the_config_and_take_values_or_files(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(TOML)
    base = tmp_path / "T_world_base.txt"
    np.savetxt(base, pose_m_deg_to_T([0.5, 0, 0.1, 0, 0, 0]), header="robot base in the world")
    s = load_robot_setup(path, tool_offset="0,0,0.12", T_world_base=str(base))
    assert np.allclose(s.T_flange_tcp, pose_m_deg_to_T([0, 0, 0.12]))
    assert np.allclose(s.T_world_base[:3, 3], [0.5, 0, 0.1])
    assert "--tool-offset" in s.source and "--T-world-base" in s.source and str(path) in s.source
    s = load_robot_setup(tool_offset=" ".join(str(v) for v in pose_m_deg_to_T([0, 0, 0.1, 10, 0, 0]).ravel()))
    assert np.allclose(T_to_pose_m_deg(s.T_flange_tcp), [0, 0, 0.1, 10, 0, 0])


@pytest.mark.parametrize("text, field, expected", [
    ("[tool]\noffset = [0, 0, 166]\n", "tool.offset", "metres, not millimetres"),
    ("[tool]\noffset = [0, 0]\n", "tool.offset", "3 or 6 numbers"),
    ("[tool]\noffset = [0, 0, 0.1]\nmatrix = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n", "tool", "not several"),
    ("[tool]\nmatrix = [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n", "tool.matrix", "not a rotation"),
    ("[tool]\nlength = 0.1\n", "tool.length", "unknown field"),
    ("[gripper]\nx = 1\n", "gripper", "unknown section"),
    ("[joint_limits]\nmax_deg = [360, 180, 170, 360, 360, 360]\n", "joint_limits.joint3", "-156 <= min < max <= 156"),
    ("[joint_limits]\nmin_deg = [0, 0, 0]\n", "joint_limits.min_deg", "6 angles"),
    ("[base]\nfile = \"missing.txt\"\n", "base", "no such file"),
    ("[tool\n", "file", "not valid TOML"),
])
def test_bad_configs_name_file_field_and_expectation(tmp_path, text, field, expected):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    with pytest.raises(RobotSetupError) as e:
        load_robot_setup(path)
    assert e.value.field == field and expected in str(e.value)
    assert ("missing.txt" in e.value.where) if field == "base" else (e.value.where == str(path))


def test_bad_flags_name_the_flag():
    with pytest.raises(RobotSetupError, match=r"--tool-offset: value: .*metres, not millimetres"):
        load_robot_setup(tool_offset="0,0,166")
    with pytest.raises(RobotSetupError, match=r"--T-world-base: value: .*neither numbers nor a file"):
        load_robot_setup(T_world_base="no/such/file.txt")


def test_model_refuses_limits_wider_than_the_arm():
    with pytest.raises(ValueError, match="joint3"):
        Nova2Model(q_max=Q_MAX + np.array([0, 0, 0.2, 0, 0, 0]))


def test_setup_model_survives_the_pipe_to_the_streaming_process():
    s = load_robot_setup(tool_offset="0,0.02,0.2,0,0,45")
    m = pickle.loads(pickle.dumps(s.model()))
    q = np.array([0.1, -0.3, 0.8, 0.0, 0.4, 0.2])
    assert np.allclose(m.fk(q), s.model().fk(q)) and np.allclose(m.q_max, s.q_max)


@dataclasses.dataclass(frozen=True, eq=False)
class FakePrepared:
    """The fields of `Prepared` that `check_setup_limits` reads and replaces."""

    plan: SimpleNamespace
    preflight: Preflight
    summary: list


def test_setup_limits_add_a_preflight_check():
    narrow = RobotSetup(q_min=-np.deg2rad([170, 90, 150, 360, 360, 360]), q_max=np.deg2rad([170, 90, 150, 360, 360, 360]))
    checks = Preflight((Check("ik", True, "fine"),))
    inside = FakePrepared(SimpleNamespace(q=np.zeros((2, 6))), checks, ["ServoJ x 2", "pre-flight OK"])
    out = check_setup_limits(inside, narrow)
    assert out.preflight.ok and out.preflight.by_name("setup-joint-limits").ok
    q = np.zeros((3, 6))
    q[2, 1] = np.deg2rad(100)
    bad = check_setup_limits(FakePrepared(SimpleNamespace(q=q), checks, ["pre-flight OK"]), narrow)
    c = bad.preflight.by_name("setup-joint-limits")
    assert not c.ok and c.waypoint == 2 and "joint2 at 100.0 deg" in c.detail
    assert bad.summary[-1].startswith("pre-flight REFUSES")
    assert check_setup_limits(inside, RobotSetup()) is inside  # the arm's own limits: nothing added
