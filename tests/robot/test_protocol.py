"""Dobot V4 wire format: request formatting and framing, reply parsing, tables, the feedback packet."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.robot.codes import (
    ALARMS,
    ERROR_MEANINGS,
    ROBOT_MODES,
    RobotMode,
    error_meaning,
    joint_limit_alarm,
    overspeed_alarm,
    param_error,
)
from pipeline.robot.feedback import (
    FEEDBACK_DTYPE,
    FEEDBACK_SIZE,
    FEEDBACK_TEST_VALUE,
    Feedback,
    find_packet_start,
    pack_feedback,
    parse_feedback,
)
from pipeline.robot.protocol import (
    DobotNotTcpMode,
    DobotProtocolError,
    Reply,
    RequestFramer,
    format_reply,
    format_request,
    parse_number_list,
    parse_reply,
    parse_request,
)

# -- requests -------------------------------------------------------------------------------------


def test_format_movj_joint_matches_the_vendor_client():
    q = [0.0, 0.0, 90.0, 0.0, -90.0, 0.0]
    assert (format_request("MovJ", joint=q, v=50)
            == "MovJ(joint={0.000000,0.000000,90.000000,0.000000,-90.000000,0.000000},v=50)")


def test_format_other_requests():
    assert format_request("EnableRobot") == "EnableRobot()"
    assert format_request("EnableRobot", 1.5) == "EnableRobot(1.500000)"
    assert format_request("SpeedFactor", 80) == "SpeedFactor(80)"
    assert format_request("EmergencyStop", True) == "EmergencyStop(1)"
    assert format_request("ToolDO", 1, 1) == "ToolDO(1,1)"
    assert format_request("GetPose", user=1, tool=0) == "GetPose(user=1,tool=0)"
    assert format_request("MovL", pose=np.array([1.0, 2, 3, 180, 0, 90]), v=60) == (
        "MovL(pose={1.000000,2.000000,3.000000,180.000000,0.000000,90.000000},v=60)")
    assert format_request("ServoJ", *[0.0] * 6, t=0.1, aheadtime=50.0, gain=500.0) == (
        "ServoJ(0.000000,0.000000,0.000000,0.000000,0.000000,0.000000,"
        "t=0.100000,aheadtime=50.000000,gain=500.000000)")
    assert format_request("SetTool", 1, "{10,10,10,0,0,0}") == "SetTool(1,{10,10,10,0,0,0})"
    assert format_request("MoveJog", "J1+") == "MoveJog(J1+)"
    assert format_request("SpeedFactor", np.int64(7)) == "SpeedFactor(7)"


@pytest.mark.parametrize("bad", [("Mov J",), ("MovJ(",), ("",)])
def test_format_rejects_bad_names(bad):
    with pytest.raises(ValueError):
        format_request(*bad)


def test_format_rejects_values_that_break_framing():
    with pytest.raises(ValueError, match="finite"):
        format_request("SpeedFactor", float("nan"))
    with pytest.raises(ValueError, match="parenthes"):
        format_request("X", "a)b")
    with pytest.raises(TypeError):
        format_request("X", object())


def test_parse_request_is_case_insensitive_and_splits_named_arguments():
    r = parse_request("movj(joint={1,2,3,4,5,6},V=50, cp=3)")
    assert r.name == "movj" and r.key == "movj"
    assert r.args == ()
    assert r.kw() == {"joint": "{1,2,3,4,5,6}", "v": "50", "cp": "3"}
    r = parse_request("ServoJ(1,2,3,4,5,6,t=0.03)")
    assert r.key == "servoj" and r.args == ("1", "2", "3", "4", "5", "6") and r.kw() == {"t": "0.03"}
    assert parse_request("GetAngle()").args == ()
    assert parse_number_list("{1, -2.5e1,3}") == (1.0, -25.0, 3.0)
    with pytest.raises(ValueError):
        parse_number_list("{1,x}")
    for junk in ["hello", "(1)", "Foo(", "Foo()bar", "1abc()"]:
        with pytest.raises(DobotProtocolError):
            parse_request(junk)


def test_framer_splits_concatenated_requests_on_the_matching_paren():
    stream = (b"EnableRobot()MovJ(joint={0.000000,0.000000,90.000000,0.000000,-90.000000,0.000000},v=50)"
              b"\nGetAngle();  ToolDO(1,1)")
    expected = ["EnableRobot()",
                "MovJ(joint={0.000000,0.000000,90.000000,0.000000,-90.000000,0.000000},v=50)",
                "GetAngle()", "ToolDO(1,1)"]
    assert RequestFramer().feed(stream) == expected
    for size in (1, 3, 7, 50):
        f, out = RequestFramer(), []
        for i in range(0, len(stream), size):
            out += f.feed(stream[i : i + size])
        assert out == expected and f.pending == ""
    f = RequestFramer()
    assert f.feed(b"MovJ(joint={1,2") == [] and f.pending == "MovJ(joint={1,2"
    assert f.feed(b",3,4,5,6})") == ["MovJ(joint={1,2,3,4,5,6})"]


def test_framer_returns_junk_and_bounds_its_buffer():
    assert RequestFramer().feed(b"garbage)RobotMode()") == ["garbage)", "RobotMode()"]
    f = RequestFramer(max_pending=100)
    with pytest.raises(DobotProtocolError, match="closing"):
        f.feed(b"x" * 200)
    assert f.pending == ""


# -- replies --------------------------------------------------------------------------------------


def test_parse_reply_samples():
    r = parse_reply("0,{5},RobotMode();")
    assert r == Reply(0, ("5",), "RobotMode()") and r.ok and r.ints() == (5,)
    r = parse_reply(b"0,{-280.9191,-211.0103,380.6188,-175.6129,2.9980,135.5864},GetPose();")
    assert r.floats() == (-280.9191, -211.0103, 380.6188, -175.6129, 2.998, 135.5864)
    assert parse_reply("0,{[]},GetErrorID();").values == ("[]",)
    r = parse_reply("0,{[[64,116],[],[],[],[],[],[]]},GetErrorID();")
    assert r.values == ("[[64,116],[],[],[],[],[],[]]",)
    r = parse_reply("-10000,{},Mov(-500,100,200,150,0,90);")
    assert r.error_id == -10000 and r.values == () and r.echo == "Mov(-500,100,200,150,0,90)"
    assert parse_reply("0,{1e-3, -2.5E+01 ,7,.5},GetAngle();\r\n").floats() == (0.001, -25.0, 7.0, 0.5)
    assert parse_reply("0,{1},MovJ(joint={1,2,3,4,5,6},v=50);").echo == "MovJ(joint={1,2,3,4,5,6},v=50)"
    assert parse_reply("0,{5.000000},RobotMode();").ints() == (5,)


def test_parse_reply_not_tcp_mode():
    for text in ("Control Mode Is Not Tcp", "Control Mode Is Not Tcp\t", b"Control Mode Is Not Tcp\t;"):
        with pytest.raises(DobotNotTcpMode, match="RequestControl"):
            parse_reply(text)


@pytest.mark.parametrize("garbage", ["", ";", "hello world;", "0,{1,2", "abc,{},X();", "0,{}X();",
                                     "0,5,RobotMode();", "\x00\xff\x10", "HTTP/1.1 200 OK\r\n"])
def test_parse_reply_rejects_garbage(garbage):
    with pytest.raises(DobotProtocolError):
        parse_reply(garbage)


def test_reply_values_that_are_not_numbers_raise_on_conversion():
    with pytest.raises(DobotProtocolError, match="non-numeric"):
        parse_reply("0,{abc},GetAngle();").floats()


def test_format_reply_round_trip():
    text = format_reply(0, [1.5, 2, "x"], "Foo(1)")
    assert text == "0,{1.500000,2,x},Foo(1);"
    assert parse_reply(text) == Reply(0, ("1.500000", "2", "x"), "Foo(1)")


# -- tables ---------------------------------------------------------------------------------------


def test_error_meanings():
    assert ERROR_MEANINGS[0] == "no error"
    assert "unknown command" in error_meaning(-10000)
    assert "number of parameters" in error_meaning(-20000)
    assert "alarm" in error_meaning(-2) and "emergency stop" in error_meaning(-3)
    assert "powered off" in error_meaning(-4)
    assert error_meaning(-30001) == "wrong type of required parameter 1"
    assert error_meaning(-40002) == "out-of-range required parameter 2"
    assert error_meaning(-50003) == "wrong type of optional parameter 3"
    assert error_meaning(-60004) == "out-of-range optional parameter 4"
    assert error_meaning(-123) == "undocumented ErrorID -123"
    assert param_error("type", 1) == -30001 and param_error("opt_range", 4) == -60004


def test_robot_modes_and_alarms():
    assert ROBOT_MODES[5].startswith("ENABLE") and ROBOT_MODES[9].startswith("ERROR")
    assert set(ROBOT_MODES) == set(range(1, 12)) == {m.value for m in RobotMode}
    limits = [joint_limit_alarm(j, s) for j in range(6) for s in (True, False)]
    assert sorted(limits) == list(range(64, 76))
    assert [overspeed_alarm(j) for j in range(6)] == list(range(48, 54))
    assert ALARMS[joint_limit_alarm(2, False)] == "J3 negative limit"
    for a in (16, 17, 18, 116, 117, 132, 133):
        assert a in ALARMS


# -- feedback -------------------------------------------------------------------------------------


PUBLISHED = {"len": 0, "digital_inputs": 8, "digital_outputs": 16, "robot_mode": 24, "timestamp": 32,
             "test_value": 48, "speed_scaling": 64, "q_target": 192, "q_actual": 432, "qd_actual": 480,
             "tool_vector_actual": 624, "tool_vector_target": 768, "user": 1012, "tool": 1013,
             "brake_status": 1025, "enable_status": 1026, "error_status": 1029, "cr_robot_type": 1031,
             "collision_state": 1038, "vibration_dis_z": 1104, "current_command_id": 1112,
             "load": 1168, "tool_value": 1248, "six_force_value": 1304, "actual_quaternion": 1384,
             "export_status": 1418, "safety_state": 1420}


def test_feedback_dtype_layout():
    assert FEEDBACK_DTYPE.itemsize == FEEDBACK_SIZE == 1440
    for name, off in PUBLISHED.items():
        assert FEEDBACK_DTYPE.fields[name][1] == off, name


def _base_packet() -> bytearray:
    buf = bytearray(FEEDBACK_SIZE)
    struct.pack_into("<H", buf, 0, 1440)
    struct.pack_into("<Q", buf, 48, 0x0123456789ABCDEF)
    return buf


def test_parse_feedback_reads_the_published_offsets():
    buf = _base_packet()
    struct.pack_into("<Q", buf, 24, 7)
    struct.pack_into("<6d", buf, 432, 1.5, -2.25, 90.0, 0.125, -90.0, 359.0)
    struct.pack_into("<6d", buf, 624, 300.0, -100.5, 400.25, 180.0, -0.5, 90.0)
    struct.pack_into("<b", buf, 1038, 1)
    struct.pack_into("<Q", buf, 1112, 123456789)
    struct.pack_into("<Q", buf, 16, 0b101)
    struct.pack_into("<B", buf, 1031, 101)
    fb = parse_feedback(bytes(buf))
    assert fb.robot_mode == 7
    assert fb.q_actual == (1.5, -2.25, 90.0, 0.125, -90.0, 359.0)
    np.testing.assert_allclose(fb.q_actual_rad, np.deg2rad(fb.q_actual))
    assert fb.tool_vector_actual == (300.0, -100.5, 400.25, 180.0, -0.5, 90.0)
    assert fb.collision_state == 1 and fb.current_command_id == 123456789
    assert fb.digital_outputs == 5 and fb.cr_robot_type == 101
    assert fb.mode_name.startswith("RUNNING")


def test_pack_feedback_writes_the_published_offsets():
    fb = Feedback(robot_mode=5, q_actual=(1, 2, 3, 4, 5, 6), tool_vector_actual=(7, 8, 9, 10, 11, 12),
                  collision_state=1, current_command_id=42)
    buf = pack_feedback(fb)
    assert len(buf) == 1440
    assert struct.unpack_from("<H", buf, 0)[0] == 1440
    assert struct.unpack_from("<Q", buf, 48)[0] == 0x0123456789ABCDEF
    assert hex(struct.unpack_from("<Q", buf, 48)[0]) == "0x123456789abcdef"  # the vendor demo's check
    assert struct.unpack_from("<Q", buf, 24)[0] == 5
    assert struct.unpack_from("<6d", buf, 432) == (1, 2, 3, 4, 5, 6)
    assert struct.unpack_from("<6d", buf, 624) == (7, 8, 9, 10, 11, 12)
    assert struct.unpack_from("<b", buf, 1038)[0] == 1
    assert struct.unpack_from("<Q", buf, 1112)[0] == 42
    assert struct.unpack_from("<B", buf, 1031)[0] == 101


def test_parse_feedback_rejects_bad_packets():
    good = bytes(_base_packet())
    parse_feedback(good)
    with pytest.raises(DobotProtocolError, match="1439 bytes"):
        parse_feedback(good[:-1])
    with pytest.raises(DobotProtocolError, match="2880 bytes"):
        parse_feedback(good * 2)
    bad = bytearray(good)
    struct.pack_into("<H", bad, 0, 1000)
    with pytest.raises(DobotProtocolError, match="length field is 1000"):
        parse_feedback(bytes(bad))
    bad = bytearray(good)
    struct.pack_into("<Q", bad, 48, 0xDEADBEEF)
    with pytest.raises(DobotProtocolError, match="test value is 0xdeadbeef"):
        parse_feedback(bytes(bad))


def test_find_packet_start():
    p = pack_feedback(Feedback())
    assert find_packet_start(p) == 0
    assert find_packet_start(b"junk" + p) == 4
    assert find_packet_start(b"\xa0\x05junk" * 20 + b"x" * 60) == -1
    assert find_packet_start(b"xx\xa0\x05" + p[2:20]) == 2  # too short to check the test value: a candidate


_deg = st.floats(-1e4, 1e4, allow_nan=False)
_six = st.tuples(*[_deg] * 6)
_u8 = st.integers(0, 255)


@settings(max_examples=60, deadline=None)
@given(mode=st.integers(1, 11), q=_six, qt=_six, qd=_six, tv=_six, tvt=_six,
       cid=st.integers(0, 2**64 - 1), col=_u8, di=st.integers(0, 2**64 - 1), do=st.integers(0, 2**64 - 1),
       speed=st.floats(0, 100), ts=st.integers(0, 2**63), en=_u8, run=_u8, err=_u8, rt=_u8, safety=_u8)
def test_feedback_round_trip(mode, q, qt, qd, tv, tvt, cid, col, di, do, speed, ts, en, run, err, rt, safety):
    fb = Feedback(robot_mode=mode, q_actual=q, q_target=qt, qd_actual=qd, tool_vector_actual=tv,
                  tool_vector_target=tvt, current_command_id=cid, collision_state=col, digital_inputs=di,
                  digital_outputs=do, speed_scaling=speed, timestamp=ts, enable_status=en, running_status=run,
                  error_status=err, cr_robot_type=rt, safety_state=safety)
    buf = pack_feedback(fb)
    assert len(buf) == FEEDBACK_SIZE
    assert parse_feedback(buf) == fb
    assert struct.unpack_from("<6d", buf, 432) == q and struct.unpack_from("<Q", buf, 1112)[0] == cid
    assert struct.unpack_from("<Q", buf, 48)[0] == FEEDBACK_TEST_VALUE
