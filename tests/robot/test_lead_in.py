"""The dispatcher's lead-in (actual joints -> the plan's start) and its last-line stream check respect the
plan's acceleration limit."""

from __future__ import annotations

import numpy as np

from pipeline.robot.dispatch.limits import check_stream
from pipeline.robot.dispatch.stream import _lead_in
from pipeline.robot.model import Nova2Model
from pipeline.robot.plan import PlanConfig
from pipeline.robot.simulator import HOME_Q_RAD
from pipeline.robot.timing import stream_kinematics

MODEL = Nova2Model()
PC = PlanConfig()


def test_the_lead_in_ramps_within_the_speed_and_acceleration_limits():
    q_to = HOME_Q_RAD + np.array([0.05, -0.04, 0.03, 0.0, -0.05, 0.02])
    lead = _lead_in(HOME_Q_RAD, q_to, PC, MODEL)
    np.testing.assert_allclose(lead[-1], q_to, atol=1e-12)
    k = stream_kinematics(np.vstack([HOME_Q_RAD, lead]), PC.servo_period_s)
    assert np.all(np.abs(k.qd) <= PC.joint_speed_limits * (1 + 1e-6))
    assert np.all(np.abs(k.qdd) <= PC.joint_accel_limits * 1.01)
    assert len(lead) > 3  # a ramp, not one jump
    assert check_stream(lead, MODEL, PC, np.eye(4), q_from=HOME_Q_RAD) == ""
    assert "would accelerate" in check_stream(lead, MODEL, PC, np.eye(4))  # without the rest it starts from
    assert _lead_in(q_to, q_to, PC, MODEL).shape == (1, 6)  # already there: one command


def test_check_stream_refuses_an_abrupt_start():
    # Full speed from the first command: within the speed limit, far over the acceleration limit.
    step = PC.joint_speed_limits[0] * PC.servo_period_s * 0.99
    stream = HOME_Q_RAD + np.outer(np.arange(1, 20) * step, [1, 0, 0, 0, 0, 0])
    why = check_stream(stream, MODEL, PC, np.eye(4), q_from=HOME_Q_RAD)
    assert "joint1 would accelerate at" in why and "x its limit" in why
