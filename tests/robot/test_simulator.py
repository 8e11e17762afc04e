"""The simulated controller over real loopback sockets: replies, state machine, motion, feedback."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.robot.client import DobotClient
from pipeline.robot.feedback import FEEDBACK_SIZE, parse_feedback
from pipeline.robot.model import QD_MAX
from pipeline.robot.protocol import parse_reply
from pipeline.robot.simulator import HOME_Q_RAD, SimController, robot_sim_main

from .helpers import free_host


class Raw:
    """A bare dashboard socket: send text, read one ';'-terminated reply."""

    def __init__(self, host: str, port: int = 29999):
        self.sock = socket.create_connection((host, port), timeout=2.0)

    def ask(self, text: str) -> str:
        self.sock.sendall(text.encode())
        return self.read()

    def read(self) -> str:
        buf = b""
        while not buf.endswith(b";"):
            chunk = self.sock.recv(1024)
            assert chunk, "simulator closed the connection"
            buf += chunk
        return buf.decode()

    def code(self, text: str) -> int:
        return parse_reply(self.ask(text)).error_id

    def close(self):
        self.sock.close()


@pytest.fixture
def raw(sim):
    r = Raw(sim.host)
    yield r
    r.close()


def wait_for(pred, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return False


def test_starts_powered_and_disabled_at_home(sim, raw):
    snap = sim.state_snapshot()
    assert snap.robot_mode == 4 and snap.powered and not snap.enabled
    np.testing.assert_allclose(snap.q_rad, HOME_Q_RAD)
    assert raw.ask("RobotMode()") == "0,{4},RobotMode();"
    angles = parse_reply(raw.ask("GetAngle()")).floats()
    np.testing.assert_allclose(np.deg2rad(angles), HOME_Q_RAD, atol=1e-5)


def test_reply_form_names_case_insensitive_and_one_write_each(sim, raw):
    assert raw.ask("EnableRobot()") == "0,{},EnableRobot();"
    assert raw.ask("robotmode()") == "0,{5},robotmode();"
    assert raw.ask("SpeedFactor(80)") == "0,{},SpeedFactor(80);"
    reply = raw.ask("MovJ(joint={0,30,-60,0,60,0},v=50)")
    assert reply == "0,{1},MovJ(joint={0,30,-60,0,60,0},v=50);"
    # Concatenated requests in one write get one reply each, in order.
    raw.sock.sendall(b"RobotMode()GetCurrentCommandID()ToolDOInstant(1,1)")
    got = ""
    while got.count(";") < 3:
        got += raw.sock.recv(1024).decode()
    parts = got.split(";")[:3]
    assert parts[0].endswith("RobotMode()") and parts[1].endswith("GetCurrentCommandID()")
    assert parts[2] == "0,{},ToolDOInstant(1,1)"
    huge = "Foo(" + "1," * 2000 + "1)"
    reply = raw.ask(huge)
    assert len(reply) < 1024 and reply.startswith("-10000,{},Foo(")


def test_unknown_commands_and_parameter_errors(sim, raw):
    assert raw.ask("Mov(-500,100,200,150,0,90)") == "-10000,{},Mov(-500,100,200,150,0,90);"
    assert raw.code("garbage)") == -10000
    for text in ("EnableRobot(1,2)", "SpeedFactor()", "SpeedFactor(1,2)", "MovJ()", "RobotMode(1)",
                 "MovJ(joint={0,0,0,0,0,0},pose={0,0,0,0,0,0})", "MovJ(joint={0,0,0,0,0,0},bogus=1)",
                 "ServoJ(1,2,3)", "GetPose(user=0)", "EmergencyStop()", "ToolDO(1)"):
        assert raw.code(text) == -20000, text
    assert raw.code("SpeedFactor(abc)") == -30001
    assert raw.code("SpeedFactor(150)") == -40001
    assert raw.code("SpeedFactor(0)") == -40001
    assert raw.code("MovJ(joint={1,2})") == -30001
    assert raw.code("MovJ(joint={a,b,c,d,e,f})") == -30001
    assert raw.code("EmergencyStop(2)") == -40001
    assert raw.code("ToolDO(3,1)") == -40001
    assert raw.code("ToolDO(1,2)") == -40002
    assert raw.code("MovJ(joint={0,0,0,0,0,0},v=150)") == -60004
    assert raw.code("MovJ(joint={0,0,0,0,0,0},v=abc)") == -50004
    assert raw.code("MovJ(joint={0,0,0,0,0,0},user=51)") == -60001
    assert raw.code("ServoJ(0,0,0,0,0,0,t=0.001)") == -60001
    assert raw.code("ServoJ(0,0,0,0,0,0,gain=5)") == -60003
    assert raw.code("EnableRobot(5)") == -40001  # payload over 2 kg
    # Queue commands need an enabled arm.
    assert raw.code("MovJ(joint={0,0,0,0,0,0})") == -1
    assert sim.state_snapshot().robot_mode == 4


def test_enable_forms_and_disable(sim, raw):
    forms = ("EnableRobot()", "EnableRobot(1.500000)", "EnableRobot(1.5,0,0,50)", "EnableRobot(1.5,0,0,50,1)")
    for text in forms:
        assert raw.code(text) == 0, text
        assert sim.state_snapshot().robot_mode == 5
        assert raw.code("DisableRobot()") == 0
        assert sim.state_snapshot().robot_mode == 4


def test_movj_runs_at_mode_7_then_idles_at_mode_5_with_its_id(sim, client):
    client.enable()
    target = [20.0, 10.0, -70.0, 5.0, 80.0, -10.0]
    cid = client.movj_joint(target)
    assert sim.state_snapshot().robot_mode == 7  # queued counts as running
    assert wait_for(lambda: sim.state_snapshot().moving, 1.0)
    snap = sim.state_snapshot()
    assert snap.current_command_id == cid and snap.robot_mode == 7
    fb = client.wait_done(cid, timeout_s=5)
    assert fb.current_command_id == cid and fb.robot_mode == 5
    np.testing.assert_allclose(client.get_angle(), target, atol=1e-3)
    np.testing.assert_allclose(fb.q_actual, target, atol=1e-6)
    assert client.get_current_command_id() == cid


def test_joint_speed_respects_limit_and_speed_factor(sim, client):
    client.enable()
    client.speed_factor(50)
    cid = client.movj_joint([40.0, 0.0, -40.0, 0.0, 40.0, 0.0])
    peak = np.zeros(6)
    while sim.state_snapshot().current_command_id != cid or sim.state_snapshot().moving:
        peak = np.maximum(peak, np.abs(sim.state_snapshot().qd_rad_s))
        time.sleep(0.004)
    assert np.all(peak <= 0.5 * QD_MAX * 1.01)
    assert np.max(peak) > 0.25 * QD_MAX[0]  # it really moved at speed


def test_movj_pose_and_movl_reach_the_flange_pose(sim, client):
    client.enable()
    start = client.get_pose()
    goal = start + np.array([40.0, -30.0, 20.0, 0, 0, 0])
    client.wait_done(client.movl(goal, v=30), timeout_s=5)
    np.testing.assert_allclose(client.get_pose()[:3], goal[:3], atol=1.0)
    client.wait_done(client.movj_pose(start), timeout_s=5)
    np.testing.assert_allclose(client.get_pose()[:3], start[:3], atol=1.0)
    fb = client.latest_feedback()
    np.testing.assert_allclose(fb.tool_vector_actual[:3], start[:3], atol=1.0)


def test_movl_path_is_straight(sim, client):
    client.enable()
    start = client.get_pose()
    goal = start + np.array([60.0, 0.0, 0.0, 0, 0, 0])
    cid = client.movl(goal, v=20)
    ys = []
    while not (sim.state_snapshot().current_command_id == cid and not sim.state_snapshot().moving):
        ys.append(client.latest_feedback().tool_vector_actual[1:3])
        time.sleep(0.01)
    np.testing.assert_allclose(np.array(ys), np.tile(start[1:3], (len(ys), 1)), atol=1.0)


def test_servoj_stream_follows_and_ignores_speed_factor(sim, client):
    client.enable()
    client.speed_factor(1)
    q0 = np.rad2deg(sim.state_snapshot().q_rad)
    ids = [client.servoj(q0 + [k * 0.5, 0, 0, 0, 0, 0], t=0.03) for k in range(1, 11)]
    fb = client.wait_done(ids[-1], timeout_s=2)
    np.testing.assert_allclose(fb.q_actual[0], q0[0] + 5.0, atol=1e-6)


def test_servoj_overspeed_raises_alarm(sim, client, raw):
    client.enable()
    q0 = np.rad2deg(sim.state_snapshot().q_rad)
    client.servoj(q0 + [0, 0, 0, 0, 30, 0], t=0.03)  # 1000 deg/s on J5
    assert wait_for(lambda: sim.state_snapshot().robot_mode == 9)
    assert client.get_error_id()[0] == (52,)
    assert raw.ask("GetErrorID()") == "0,{[[52],[],[],[],[],[],[]]},GetErrorID();"


def test_joint_limit_violation_then_clear_and_recover(sim, client, raw):
    client.enable()
    raw.ask("MovJ(joint={0,0,170,0,0,0})")  # J3 is limited to +-156 deg
    assert wait_for(lambda: sim.state_snapshot().robot_mode == 9)
    assert sim.state_snapshot().alarms == (68,)
    q_stuck = sim.state_snapshot().q_rad
    # Only ClearError, GetErrorID, EmergencyStop, Stop and RobotMode are accepted in the error state.
    assert raw.code("GetAngle()") == -2
    assert raw.code("MovJ(joint={0,0,0,0,0,0})") == -2
    assert raw.code("EnableRobot()") == -2
    assert raw.ask("RobotMode()") == "0,{9},RobotMode();"
    assert raw.code("Stop()") == 0
    np.testing.assert_allclose(sim.state_snapshot().q_rad, q_stuck)
    assert raw.code("ClearError()") == 0
    assert sim.state_snapshot().robot_mode == 4
    client.enable()
    cid = client.movj_joint([0.0, 10.0, -100.0, 0.0, 90.0, 0.0])
    client.wait_done(cid, timeout_s=5)
    assert sim.state_snapshot().robot_mode == 5 and sim.state_snapshot().alarms == ()


def test_negative_limit_alarm_id(sim, client):
    client.enable()
    client.movj_joint([0.0, -185.0, 0.0, 0.0, 0.0, 0.0])
    assert wait_for(lambda: sim.state_snapshot().robot_mode == 9)
    assert sim.state_snapshot().alarms == (67,)


def test_unreachable_pose_raises_alarm_18(sim, client):
    client.enable()
    client.movj_pose([2000.0, 0.0, 300.0, 180.0, 0.0, 0.0])
    assert wait_for(lambda: sim.state_snapshot().robot_mode == 9)
    assert client.alarms() == (18,)


def test_emergency_stop_and_recovery(sim, client, raw):
    client.enable()
    client.speed_factor(20)
    client.movj_joint([60.0, 0.0, -40.0, 0.0, 40.0, 0.0])
    assert wait_for(lambda: sim.state_snapshot().moving)
    assert raw.code("EmergencyStop(1)") == 0
    snap = sim.state_snapshot()
    assert snap.robot_mode == 9 and snap.estop and not snap.enabled and not snap.moving
    assert set(snap.alarms) == {116, 132}
    fb = client.latest_feedback(0.5)
    time.sleep(0.05)
    fb = client.latest_feedback()
    assert fb.robot_mode == 9 and fb.error_status == 1 and not (fb.safety_state & 1)
    for text in ("GetAngle()", "EnableRobot()", "ClearError()", "MovJ(joint={0,0,0,0,0,0})"):
        assert raw.code(text) == -3, text
    assert raw.code("RobotMode()") == 0 and raw.code("GetErrorID()") == 0
    assert raw.code("EmergencyStop(0)") == 0
    assert raw.code("EnableRobot()") == -2  # alarm still to be cleared
    assert raw.code("ClearError()") == 0
    assert raw.code("EnableRobot()") == 0
    cid = client.movj_joint([0.0, 10.0, -90.0, 0.0, 90.0, 0.0])
    client.wait_done(cid, timeout_s=5)


def test_dashboard_drop_mid_motion_halts_the_arm(sim):
    r = Raw(sim.host)
    r.ask("EnableRobot()")
    r.ask("SpeedFactor(10)")
    r.ask("MovJ(joint={90,0,-30,0,30,0})")  # several seconds at 10 %
    r.ask("MovJ(joint={-90,0,-30,0,30,0})")
    assert wait_for(lambda: sim.state_snapshot().moving)
    time.sleep(0.05)
    r.close()
    time.sleep(0.1)
    q1 = sim.state_snapshot().q_rad
    time.sleep(0.2)
    snap = sim.state_snapshot()
    np.testing.assert_array_equal(snap.q_rad, q1)
    assert not snap.moving and snap.queue_length == 0 and snap.robot_mode == 5


def test_stop_pause_continue(sim, client):
    client.enable()
    client.speed_factor(40)
    cid = client.movj_joint([20.0, 30.0, -70.0, 0.0, 70.0, 0.0])
    assert wait_for(lambda: sim.state_snapshot().moving)
    client.pause()
    time.sleep(0.03)
    snap = sim.state_snapshot()
    assert snap.robot_mode == 10
    time.sleep(0.05)
    np.testing.assert_array_equal(sim.state_snapshot().q_rad, snap.q_rad)
    with pytest.raises(TimeoutError):
        client.wait_done(cid, timeout_s=0.1)
    client.continue_()
    client.wait_done(cid, timeout_s=5)
    client.movj_joint([0.0, 0.0, -90.0, 0.0, 90.0, 0.0])
    client.movj_joint([10.0, 0.0, -90.0, 0.0, 90.0, 0.0])
    assert wait_for(lambda: sim.state_snapshot().moving)
    client.stop()
    snap = sim.state_snapshot()
    assert snap.queue_length == 0 and not snap.moving and snap.robot_mode == 5


def test_tool_do_is_queued_and_instant_is_not(sim, client):
    client.enable()
    steps = []
    sim.on_step = lambda t, q, bits: steps.append((t, q.copy(), bits))
    mid = client.movj_joint([10.0, 0.0, -80.0, 0.0, 80.0, 0.0])
    did = client.tool_do(1, True)
    assert did == mid + 1
    assert client.get_tool_do(1) == 0  # waits behind the motion
    client.wait_done(did, timeout_s=5)
    assert client.get_tool_do(1) == 1 and sim.state_snapshot().tool_do == 0b01
    client.tool_do_instant(2, True)
    assert client.get_tool_do(2) == 1 and sim.state_snapshot().tool_do == 0b11
    client.tool_do_instant(1, False)
    assert sim.state_snapshot().tool_do == 0b10
    assert wait_for(lambda: steps and steps[-1][2] == 0b10)
    assert all(b == 0 for _, _, b in steps[:3])
    ts = [t for t, _, _ in steps]
    assert ts == sorted(ts)
    np.testing.assert_allclose(steps[-1][1], np.deg2rad([10.0, 0.0, -80.0, 0.0, 80.0, 0.0]), atol=1e-9)
    assert sim.last_hook_error is None


def test_power_off_start_and_power_on(host):
    with SimController(host, powered=False) as sim:
        r = Raw(host)
        assert r.ask("RobotMode()") == "0,{3},RobotMode();"
        assert r.code("EnableRobot()") == -4
        assert r.code("PowerOn()") == 0
        assert r.code("EnableRobot()") == 0
        assert sim.state_snapshot().robot_mode == 5
        r.close()


def test_received_records_every_request(sim, raw):
    raw.ask("RobotMode()")
    raw.sock.sendall(b"nonsense(1")  # incomplete: not yet a request
    time.sleep(0.05)
    assert [t for _, t in sim.received()] == ["RobotMode()"]
    raw.sock.sendall(b")")
    assert raw.read() == "-10000,{},nonsense(1);"
    texts = [t for _, t in sim.received()]
    assert texts == ["RobotMode()", "nonsense(1)"]
    ts = [t for t, _ in sim.received()]
    assert ts == sorted(ts) and ts[0] >= 0


def test_feedback_every_8ms_in_whole_packets(sim):
    s = socket.create_connection((sim.host, 30004), timeout=2.0)
    s.recv(FEEDBACK_SIZE)  # let the stream start
    sizes, t0 = [], time.monotonic()
    while time.monotonic() - t0 < 0.5:
        data = s.recv(FEEDBACK_SIZE)
        sizes.append(len(data))
        fb = parse_feedback(data)
    s.close()
    assert all(n == FEEDBACK_SIZE for n in sizes)
    assert 25 <= len(sizes) <= 90, len(sizes)  # 62.5 expected
    assert fb.robot_mode == 4 and fb.cr_robot_type == 101
    np.testing.assert_allclose(fb.q_actual_rad, HOME_Q_RAD, atol=1e-9)


def test_several_controllers_side_by_side():
    hosts = [free_host(), free_host()]
    with SimController(hosts[0]) as a, SimController(hosts[1]) as b:
        with DobotClient(a.host) as ca, DobotClient(b.host) as cb:
            ca.enable()
            assert ca.robot_mode() == 5 and cb.robot_mode() == 4
            assert a.state_snapshot().enabled and not b.state_snapshot().enabled


def test_restart_on_the_same_address(host):
    for _ in range(2):
        with SimController(host):
            with DobotClient(host) as c:
                assert c.robot_mode() == 4


def test_robot_sim_main_serves_until_ctrl_c(host):
    # Ctrl-C as a terminal delivers it: a shell that starts this test run in the background has
    # the run inherit SIGINT ignored, which Python then keeps for the child too.
    code = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from pipeline.robot.simulator import robot_sim_main; "
            f"raise SystemExit(robot_sim_main({host!r}, 29999, 30004))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=Path(__file__).resolve().parents[2])
    try:
        banner = proc.stdout.readline()
        assert f"dashboard {host}:29999" in banner and f"feedback {host}:30004" in banner
        with DobotClient(host) as c:
            assert c.robot_mode() == 4
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0
    assert "RobotMode()  ->  0,{4},RobotMode();" in out


def test_robot_sim_main_reports_a_taken_port(sim, capsys):
    assert robot_sim_main(sim.host, 29999, 30004) == 1
    assert "cannot listen" in capsys.readouterr().out
