"""The simulator against a client with the vendor client's habits (notes/dobot-nova2.md 1.7).

The client below is written here from the documented behaviour, not copied: one `recv(1024)` per
reply with no framing, the feedback read with `recv(144000)` plus the length and test-value checks,
`{:f}` floats, the fixed ports only. It uses struct at the published offsets, independent of
pipeline.robot.protocol and pipeline.robot.feedback.
"""

from __future__ import annotations

import re
import socket
import struct
import time

import numpy as np
import pytest

from pipeline.robot.simulator import SimController


class VendorStyleClient:
    def __init__(self, ip: str, port: int):
        if port not in (29999, 30004, 30005):
            raise ValueError(f"Connect to dashboard server need use port {port} !")
        self.sock = socket.socket()
        self.sock.settimeout(3.0)
        self.sock.connect((ip, port))

    def send_recv(self, text: str) -> str:
        self.sock.send(text.encode("utf-8"))
        return self.sock.recv(1024).decode("utf-8")  # exactly one read per reply

    def enable_robot(self) -> str:
        return self.send_recv("EnableRobot()")

    def movj_joint(self, j, v: int) -> str:
        return self.send_recv("MovJ(joint={" + ",".join("{:f}".format(x) for x in j) + "},v=" + str(v) + ")")

    def get_angle(self) -> str:
        return self.send_recv("GetAngle()")

    def read_feedback(self) -> bytes:
        has_read = 0
        data = bytes()
        while has_read < 1440:
            temp = self.sock.recv(144000)
            if len(temp) > 1440:  # a backlog: read again for the newest
                temp = self.sock.recv(144000)
            for _ in range(5):
                if len(temp) >= 1440:
                    break
                temp += self.sock.recv(144000)
            else:
                raise RuntimeError(f"short feedback read: {len(temp)} bytes")
            data, has_read = temp, len(temp)
        return data[0:1440]


def parse_result_id(reply: str) -> list[int]:
    if "Not Tcp" in reply:
        raise RuntimeError("Control Mode Is Not Tcp")
    m = re.match(r"^(-?\d+),\{(.*?)\},", reply)
    assert m, reply
    return [int(m.group(1))] + [int(v) for v in m.group(2).split(",") if v]


def decode(packet: bytes) -> dict:
    return {
        "len": struct.unpack_from("<H", packet, 0)[0],
        "test": struct.unpack_from("<Q", packet, 48)[0],
        "mode": struct.unpack_from("<Q", packet, 24)[0],
        "q": struct.unpack_from("<6d", packet, 432),
        "cid": struct.unpack_from("<Q", packet, 1112)[0],
    }


@pytest.fixture
def vendor(host):
    with SimController(host) as sim:
        dash, feed = VendorStyleClient(host, 29999), VendorStyleClient(host, 30004)
        yield sim, dash, feed
        dash.sock.close()
        feed.sock.close()


def test_vendor_style_run_point(vendor):
    sim, dash, feed = vendor
    assert dash.enable_robot() == "0,{},EnableRobot();"
    target = [30.0, 10.0, -80.0, 0.0, 70.0, 15.0]
    reply = dash.movj_joint(target, 50)
    assert reply.startswith("0,{") and reply.endswith("},MovJ(joint={30.000000,10.000000,-80.000000,"
                                                      "0.000000,70.000000,15.000000},v=50);")
    error_id, command_id = parse_result_id(reply)
    assert error_id == 0
    deadline, seen = time.monotonic() + 10, 0
    while True:
        fb = decode(feed.read_feedback())
        seen += 1
        assert fb["len"] == 1440 and hex(fb["test"]) == "0x123456789abcdef"
        if fb["cid"] == command_id and fb["mode"] == 5:
            break
        assert time.monotonic() < deadline, "move never completed"
    assert seen > 2
    np.testing.assert_allclose(fb["q"], target, atol=1e-6)
    reply = dash.get_angle()
    assert reply.endswith(",GetAngle();")
    angles = [float(v) for v in re.search(r"\{(.*)\}", reply).group(1).split(",")]
    np.testing.assert_allclose(angles, target, atol=1e-3)


def test_vendor_style_single_reads_stay_in_step(vendor):
    _, dash, _ = vendor
    for _ in range(50):
        assert dash.send_recv("RobotMode()") == "0,{4},RobotMode();"
        assert dash.get_angle().endswith("},GetAngle();")
    assert dash.send_recv("GetErrorID()") == "0,{[[],[],[],[],[],[],[]]},GetErrorID();"


def test_vendor_port_check():
    with pytest.raises(ValueError, match="need use port 30003"):
        VendorStyleClient("127.0.0.1", 30003)
