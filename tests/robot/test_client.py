"""DobotClient against the simulator and against fake controllers that misbehave."""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest

from pipeline.robot.client import DobotAlarm, DobotClient, DobotConnectionError, DobotError, DobotTimeout
from pipeline.robot.feedback import FEEDBACK_SIZE, Feedback, pack_feedback
from pipeline.robot.protocol import DobotNotTcpMode, DobotProtocolError
from pipeline.robot.simulator import SimController

from .helpers import FakeController, free_host, read_request


def sent(sim) -> list[str]:
    return [t for _, t in sim.received()]


def test_every_helper_sends_the_documented_text(sim, client):
    client.power_on()
    client.enable()
    client.disable()
    client.enable(1.5)
    client.enable(1.5, center_m=[0.0, 0.0, 0.05])
    client.enable(1.5, center_m=[0.0, 0.0, 0.05], check=True)
    client.clear_error()
    client.speed_factor(80)
    mid = client.movj_joint([0, 0, -90, 0, 90, 0], v=50)
    client.wait_done(mid, timeout_s=5)
    pose = client.get_pose()
    pid = client.movj_pose(pose, v=40, a=30, cp=0, user=0, tool=0)
    lid = client.movl(pose, v=60)
    lid2 = client.movl(pose, speed_mm_s=100)
    sid = client.servoj([0, 0, -90, 0, 90, 0], t=0.05, aheadtime=50, gain=500)
    tid = client.tool_do(1, True)
    client.tool_do_instant(2, False)
    assert [mid, pid, lid, lid2, sid, tid] == list(range(mid, mid + 6))
    client.wait_done(tid, timeout_s=5)
    assert client.get_current_command_id() == tid
    client.pause()
    client.continue_()
    client.stop()
    assert client.robot_mode() == 5
    assert client.get_error_id() == ((), (), (), (), (), (), ())
    client.emergency_stop(True)
    assert client.robot_mode() == 9
    client.emergency_stop(False)
    client.clear_error()
    p = ",".join(f"{v:f}" for v in pose)
    texts = sent(sim)
    expected = [
        "PowerOn()", "EnableRobot()", "DisableRobot()", "EnableRobot(1.500000)",
        "EnableRobot(1.500000,0.000000,0.000000,50.000000)",
        "EnableRobot(1.500000,0.000000,0.000000,50.000000,1)", "ClearError()", "SpeedFactor(80)",
        "MovJ(joint={0.000000,0.000000,-90.000000,0.000000,90.000000,0.000000},v=50)", "GetPose()",
        f"MovJ(pose={{{p}}},user=0,tool=0,a=30,v=40,cp=0)", f"MovL(pose={{{p}}},v=60)",
        f"MovL(pose={{{p}}},speed=100)",
        "ServoJ(0.000000,0.000000,-90.000000,0.000000,90.000000,0.000000,t=0.050000,aheadtime=50.000000,"
        "gain=500.000000)",
        "ToolDO(1,1)", "ToolDOInstant(2,0)",
    ]
    expected += ["GetCurrentCommandID()", "Pause()", "Continue()", "Stop()", "RobotMode()", "GetErrorID()",
                 "EmergencyStop(1)", "RobotMode()", "EmergencyStop(0)", "ClearError()"]
    assert texts == expected


def test_get_angle_get_pose_and_feedback_agree(sim, client):
    fb = client.latest_feedback()
    np.testing.assert_allclose(client.get_angle(), fb.q_actual, atol=1e-4)
    np.testing.assert_allclose(client.get_pose(), fb.tool_vector_actual, atol=1e-4)
    np.testing.assert_allclose(fb.q_actual_rad, sim.state_snapshot().q_rad, atol=1e-9)
    assert client.robot_mode() == fb.robot_mode == 4


def test_error_replies_raise_with_code_meaning_and_command(client):
    with pytest.raises(DobotError) as e:
        client.send("Bogus(1)")
    assert (e.value.code, e.value.meaning, e.value.command) == (-10000, "unknown command", "Bogus(1)")
    with pytest.raises(DobotError) as e:
        client.send("EnableRobot(1,2)")
    assert e.value.code == -20000 and "number of parameters" in str(e.value)
    with pytest.raises(DobotError, match="-40001"):
        client.speed_factor(150)
    with pytest.raises(DobotError, match=r"-1: execution failed"):
        client.movj_joint([0] * 6)  # not enabled
    assert client.send_raw("Bogus()").error_id == -10000
    with pytest.raises(ValueError, match="6 finite joint angles"):
        client.movj_joint([0, 0, 0])


def test_wait_done_raises_the_alarm_of_a_limit_violation(client):
    client.enable()
    cid = client.movj_joint([0, 0, 170, 0, 0, 0])
    with pytest.raises(DobotAlarm) as e:
        client.wait_done(cid, timeout_s=3)
    assert e.value.alarms == (68,) and "J3 positive limit" in str(e.value)
    client.clear_error()
    client.enable()
    client.wait_done(client.movj_joint([0, 20, -90, 0, 70, 0]), timeout_s=5)


def test_wait_done_times_out_and_notices_disable(sim, client):
    client.enable()
    client.speed_factor(10)
    cid = client.movj_joint([40, 0, -40, 0, 40, 0])
    t0 = time.monotonic()
    with pytest.raises(DobotTimeout, match=f"command {cid} not done"):
        client.wait_done(cid, timeout_s=0.2)
    assert time.monotonic() - t0 < 1.0
    client.disable()
    with pytest.raises(DobotError, match="left the enabled state"):
        client.wait_done(cid, timeout_s=2)


def test_latest_feedback_is_fresh(sim, client):
    a = client.latest_feedback()
    time.sleep(0.05)
    b = client.latest_feedback(max_age_s=0.05)
    assert b.run_time > a.run_time and client.feedback_count > 3


def test_feedback_stops_when_the_controller_goes_away(host):
    sim = SimController(host).start()
    c = DobotClient(host, timeout_s=1.0).connect()
    c.latest_feedback()
    sim.stop()
    time.sleep(0.1)
    with pytest.raises(DobotTimeout, match="closed the feedback connection"):
        c.latest_feedback(max_age_s=0.05)
    with pytest.raises((DobotConnectionError, DobotTimeout)):
        c.robot_mode()
    c.close()


# -- misbehaving controllers ----------------------------------------------------------------------


@pytest.fixture
def fake(host):
    made = []

    def make(behaviour, port=29999):
        f = FakeController(host, port, behaviour)
        made.append(f)
        return f

    yield make
    for f in made:
        f.close()


def _answer(text: bytes):
    def behaviour(conn, stop):
        while read_request(conn, stop):
            conn.sendall(text)
    return behaviour


def _silent(conn, stop):
    while read_request(conn, stop):
        pass


def test_garbage_reply_is_a_protocol_error(host, fake):
    fake(_answer(b"HTTP/1.1 400 Bad Request\r\n\r\n;"))
    c = DobotClient(host, timeout_s=1.0).connect(feedback=False)
    t0 = time.monotonic()
    with pytest.raises(DobotProtocolError, match=f"garbage from {host}:29999 \\(RobotMode\\(\\)\\)"):
        c.robot_mode()
    assert time.monotonic() - t0 < 0.5
    c.close()


def test_garbage_without_terminator_times_out_with_what_it_got(host, fake):
    fake(_answer(b"\x00\x01 hello"))
    c = DobotClient(host, timeout_s=0.5).connect(feedback=False)
    t0 = time.monotonic()
    with pytest.raises(DobotTimeout, match=r"without the closing ';'"):
        c.robot_mode()
    assert 0.4 < time.monotonic() - t0 < 1.5
    c.close()


def test_silent_controller_times_out(host, fake):
    fake(_silent)
    c = DobotClient(host, timeout_s=0.5).connect(feedback=False)
    t0 = time.monotonic()
    with pytest.raises(DobotTimeout, match=f"no complete reply from {host}:29999 \\(GetAngle\\(\\)\\)"):
        c.get_angle()
    assert 0.4 < time.monotonic() - t0 < 1.5
    c.close()


def test_not_tcp_mode_answer(host, fake):
    fake(_answer(b"Control Mode Is Not Tcp\t"))
    with pytest.raises(DobotNotTcpMode, match="RequestControl"):
        DobotClient(host, timeout_s=2.0).connect(feedback=False).enable()


def test_reply_out_of_step_is_detected(host, fake):
    fake(_answer(b"0,{5},RobotMode();"))
    c = DobotClient(host, timeout_s=1.0).connect(feedback=False)
    assert c.robot_mode() == 5
    with pytest.raises(DobotProtocolError, match="out of step"):
        c.get_angle()
    c.close()


def test_controller_that_hangs_up(host, fake):
    def hang_up(conn, stop):
        read_request(conn, stop)
    fake(hang_up)
    c = DobotClient(host, timeout_s=1.0).connect(feedback=False)
    with pytest.raises(DobotConnectionError, match="closed the connection without replying"):
        c.robot_mode()
    c.close()


def test_nothing_listening(host):
    with pytest.raises(DobotConnectionError, match=f"cannot connect to {host}:29999"):
        DobotClient(host, timeout_s=0.5).connect()
    with pytest.raises(DobotConnectionError, match="not connected"):
        DobotClient(host).robot_mode()


def test_feedback_reader_reassembles_partial_reads(host, fake):
    packets = [pack_feedback(Feedback(robot_mode=5, current_command_id=i)) for i in range(1, 6)]
    stream = b"".join(packets)

    def dribble(conn, stop):
        for i in range(0, len(stream), 100):  # 100-byte pieces, never aligned to a packet
            conn.sendall(stream[i : i + 100])
            time.sleep(0.001)
        while not stop.is_set():
            time.sleep(0.01)

    fake(_silent)
    fake(dribble, port=30004)
    c = DobotClient(host, timeout_s=1.0).connect()
    deadline = time.monotonic() + 2
    while c.feedback_count < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert c.feedback_count == 5
    assert c.latest_feedback(max_age_s=1.0).current_command_id == 5
    c.close()


def test_feedback_garbage_is_reported_and_resynchronised(host, fake):
    good = pack_feedback(Feedback(robot_mode=5, current_command_id=7))
    bad = bytearray(good)
    struct.pack_into("<Q", bad, 48, 0)

    def stream(conn, stop):
        conn.sendall(bytes(bad) + b"junk!" + good)
        while not stop.is_set():
            time.sleep(0.01)

    fake(_silent)
    fake(stream, port=30004)
    c = DobotClient(host, timeout_s=1.0).connect()
    fb = c.latest_feedback(max_age_s=1.0)
    assert fb.current_command_id == 7 and c.feedback_count == 1
    c.close()


def test_feedback_of_only_garbage_is_a_clear_error():
    host = free_host()

    def only_garbage(conn, stop):
        while not stop.is_set():
            conn.sendall(b"\x55" * FEEDBACK_SIZE)
            time.sleep(0.008)

    dash, fb = FakeController(host, 29999, _silent), FakeController(host, 30004, only_garbage)
    try:
        c = DobotClient(host, timeout_s=1.0).connect()
        with pytest.raises(DobotTimeout, match="none received.*bad feedback packet"):
            c.latest_feedback(max_age_s=0.2)
        c.close()
    finally:
        dash.close()
        fb.close()


def test_silent_feedback_is_a_timeout(host, fake):
    fake(_silent)
    fake(_silent, port=30004)
    c = DobotClient(host, timeout_s=1.0).connect()
    t0 = time.monotonic()
    with pytest.raises(DobotTimeout, match="no feedback from .*30004 within 0.2 s"):
        c.latest_feedback(max_age_s=0.2)
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(DobotTimeout):
        c.wait_done(1, timeout_s=0.3, max_age_s=0.1)
    c.close()


def test_socket_level_connect_timeout_is_clear(monkeypatch):
    def slow(*a, **k):
        raise socket.timeout("timed out")
    monkeypatch.setattr(socket, "create_connection", slow)
    with pytest.raises(DobotTimeout, match="connecting to 10.0.0.1:29999 timed out"):
        DobotClient("10.0.0.1", timeout_s=0.1).connect()
