"""Contacts along the motion: the executed trajectory is sampled at the servo period, and a gripper or a
carried object more than 5 mm inside another body fails the trial, with the bodies, the depth and the time."""

from __future__ import annotations

import re

import numpy as np
import pytest

from pipeline.core.config import SERVO_PERIOD_S
from pipeline.sim import MAX_PENETRATION_M, execute
from pipeline.sim import _geometry as geo
from pipeline.sim._contact import ContactProbe, sample_motion
from pipeline.sim._execute import grasp_holds
from pipeline.sim._render import FINGER_T, FINGER_TIP, GRIPPER_OPEN
from tests.sim.test_execute import oracle

REASON = re.compile(r"(the gripper|green_block) enters (the table|red_block) by (\d+) mm at t=(\d+\.\d\d) s")


def _shifted(T: np.ndarray, dx=0.0, dy=0.0, dz=0.0) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += (dx, dy, dz)
    return out


def _penetrations(record) -> dict[tuple[str, str], dict]:
    return {(c["a"], c["b"]): c for c in record["contacts"] if c["kind"] == "penetration"}


def test_the_limit_is_5_mm():
    assert MAX_PENETRATION_M == 0.005


def test_motion_is_sampled_at_the_servo_period_with_slerp():
    a = geo.pose(np.eye(3), [0.4, 0.0, 0.1])
    b = geo.pose(geo.rot_axis([0, 0, 1.0], np.radians(90.0)), [0.4, 0.2, 0.1])
    m = sample_motion(np.stack([a, b]), t_s=np.array([0.0, 0.3]))
    np.testing.assert_allclose(np.diff(m.t_s), SERVO_PERIOD_S, atol=1e-12)
    assert len(m.t_s) == 11 and m.timing == "given"
    np.testing.assert_array_equal(m.T_world_ee[m.pose_sample], np.stack([a, b]))  # the poses, bit for bit
    mid = m.T_world_ee[5]  # t = 0.15 s, halfway
    np.testing.assert_allclose(mid[:3, 3], [0.4, 0.1, 0.1], atol=1e-12)
    assert geo.rotation_angle_deg(a[:3, :3], mid[:3, :3]) == pytest.approx(45.0, abs=1e-9)
    assert geo.rotation_angle_deg(mid[:3, :3], b[:3, :3]) == pytest.approx(45.0, abs=1e-9)
    with pytest.raises(ValueError, match="strictly increasing"):
        sample_motion(np.stack([a, b]), t_s=np.array([0.0, 0.0]))


def test_without_timestamps_no_point_moves_faster_than_the_tcp_limit():
    a = geo.pose(np.eye(3), [0.4, 0.0, 0.1])
    traj = np.stack([_shifted(a, dy=0.01 * k * k) for k in range(6)])  # the last step is 9 cm
    m = sample_motion(traj)
    assert m.timing == "constant-rate"
    assert m.pose_period_s == pytest.approx(0.09 / 0.25)
    np.testing.assert_allclose(m.pose_t_s, m.pose_period_s * np.arange(6))
    assert np.linalg.norm(np.diff(m.T_world_ee[:, :3, 3], axis=0), axis=1).max() <= 0.25 * SERVO_PERIOD_S + 1e-12


def _sweep_across_red(w, T_grasp, lift: float) -> np.ndarray:
    """Grasp, lift by `lift`, then one long step over to the far side of the red block, then put down."""
    red = w.obj("red_block").pose[:3, 3]
    far = red[1] - 0.12
    p1 = _shifted(T_grasp, dz=lift)
    p2 = _shifted(p1, dx=red[0] - p1[0, 3], dy=far - p1[1, 3])
    return np.stack([T_grasp, p1, p2, _shifted(p2, dz=-lift)])


def test_a_carried_object_swept_through_another_between_two_clear_poses_fails():
    w, _, T_grasp = oracle("stack")
    red_top = w.obj("red_block").height()
    lift = 0.03  # the green block's bottom stays below the red block's top
    traj = _sweep_across_red(w, T_grasp, lift)

    # Judged at the poses only (one sample per pose: a servo period longer than the trajectory), every
    # pose is clear of the red block.
    _, rec0 = execute(w, traj, T_grasp, "green_block", t_s=np.arange(4.0), servo_period_s=10.0)
    assert rec0["motion"]["samples"] == 4
    assert not [k for k in _penetrations(rec0) if "red_block" in k], rec0["contacts"]

    v, rec = execute(w, traj, T_grasp, "green_block")
    assert not v.success
    pens = _penetrations(rec)
    c = pens[("green_block", "red_block")]
    overlap = red_top - lift  # the green bottom at z = lift, the red top at red_top
    assert c["max_depth"] == pytest.approx(overlap, abs=0.002)
    t_pose = rec["motion"]["t_pose_s"]
    assert t_pose[1] < c["t_s"] < t_pose[2]  # between the two poses
    m = REASON.search(v.reason)
    assert m and m.group(1) == "green_block" and m.group(2) == "red_block", v.reason
    assert int(m.group(3)) == round(c["max_depth"] * 1000) and float(m.group(4)) == pytest.approx(c["t_s"], abs=0.005)
    assert not any(ch["passed"] for ch in v.details["checks"] if "enters" in ch["text"])
    # The fingers hold the green block above the red block's top: the gripper itself stays clear.
    assert ("gripper", "red_block") not in pens or pens[("gripper", "red_block")]["max_depth"] <= MAX_PENETRATION_M


def test_the_gripper_swept_through_an_object_fails_with_the_bodies_depth_and_time():
    w, _, T_grasp = oracle("stack")
    red = w.obj("red_block").pose[:3, 3]
    # No grasp (the gripper never comes near the green block); the fingertips 1 cm under the red top, one
    # open finger over the red block's centre (the open fingers would straddle it).
    z = w.obj("red_block").height() - 0.01 + FINGER_TIP
    finger = (GRIPPER_OPEN + FINGER_T) / 2 * T_grasp[:3, 0]
    start = geo.pose(T_grasp[:3, :3], [red[0] + finger[0], red[1] + 0.12 + finger[1], z])
    traj = np.stack([start, _shifted(start, dy=-0.24)])
    v, rec = execute(w, traj, T_grasp, "green_block")
    assert not rec["grasp"]["attached"] and not v.success
    c = _penetrations(rec)[("gripper", "red_block")]
    assert c["max_depth"] == pytest.approx(0.01, abs=0.002)
    assert 0.0 < c["t_s"] < rec["motion"]["t_pose_s"][-1]
    assert f"the gripper enters red_block by {round(c['max_depth'] * 1000)} mm at t={c['t_s']:.2f} s" in v.reason
    # The same sweep 2 cm higher passes over it.
    _, rec2 = execute(w, np.stack([_shifted(T, dz=0.02) for T in traj]), T_grasp, "green_block")
    assert ("gripper", "red_block") not in _penetrations(rec2)


def test_the_table_is_a_body_too():
    w, _, T_grasp = oracle("stack")
    traj = np.stack([T_grasp, _shifted(T_grasp, dz=-0.012), T_grasp])  # press the held block into the table
    v, rec = execute(w, traj, T_grasp, "green_block")
    assert not v.success
    c = _penetrations(rec)[("green_block", "table")]
    assert c["max_depth"] == pytest.approx(0.012, abs=1e-9)  # the block's bottom face, exactly
    assert c["t_s"] == pytest.approx(rec["motion"]["t_pose_s"][1])
    assert ("gripper", "table") not in _penetrations(rec)  # the fingertips stay 1 mm above it
    assert f"green_block enters the table by 12 mm at t={c['t_s']:.2f} s" in v.reason


def test_a_clean_pick_and_place_still_succeeds_with_every_servo_sample_checked():
    w, ee, T_grasp = oracle("stack")
    v, rec = execute(w, ee, T_grasp, "green_block")
    assert v.success, v.reason
    motion = rec["motion"]
    assert motion["timing"] == "constant-rate" and motion["servo_period_s"] == SERVO_PERIOD_S
    assert motion["samples"] > 2 * len(ee)
    assert motion["samples"] == pytest.approx(motion["t_pose_s"][-1] / SERVO_PERIOD_S, abs=len(ee))
    assert "nothing enters another body by more than 5 mm" in v.reason
    assert all(c["max_depth"] <= MAX_PENETRATION_M for c in _penetrations(rec).values())
    assert v.details["max_penetration_m"] == MAX_PENETRATION_M


def test_the_grasped_object_is_exempt_from_the_grippers_check():
    w, ee, T_grasp = oracle("stack")
    R = geo.pose(geo.rot_axis([0, 1.0, 0], np.radians(45.0)))  # a grasp tilted 45 deg about the finger width
    T = T_grasp @ R
    holds, width, _ = grasp_holds(w, "green_block", T)
    g = w.index("green_block")
    inside = ContactProbe(w).gripper_object(T, width, g, w.objects[g].pose)
    assert holds and inside > MAX_PENETRATION_M  # the tilted fingers and palm cut into the block they hold
    v, rec = execute(w, ee @ R, T, "green_block")  # the block moves as with the upright grasp
    assert v.success, v.reason
    assert ("gripper", "green_block") not in _penetrations(rec)


def test_the_object_is_not_exempt_when_it_is_not_held():
    w, _, T_grasp = oracle("stack")
    # One open finger down the middle of the green block: 4.8 cm off the grasp, which is never reached.
    T = _shifted(T_grasp, *((GRIPPER_OPEN + FINGER_T) / 2 * T_grasp[:3, 0]))
    v, rec = execute(w, np.stack([T, _shifted(T, dz=0.001)]), T_grasp, "green_block")
    assert rec["grasp"]["holds"] and not rec["grasp"]["attached"]
    assert _penetrations(rec)[("gripper", "green_block")]["max_depth"] > MAX_PENETRATION_M
    assert "the gripper enters green_block" in v.reason


@pytest.mark.parametrize("task", ["stack", "place-securely", "open-lid"])
def test_the_release_onto_a_support_is_not_a_penetration(task):
    w, ee, T_grasp = oracle(task)
    v, rec = execute(w, ee, T_grasp, w.grasp_object)
    assert v.success, v.reason
    assert rec["released"]
    assert all(c["max_depth"] <= MAX_PENETRATION_M for c in _penetrations(rec).values()), rec["contacts"]

