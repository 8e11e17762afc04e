"""Property: whatever trajectory a trial hands the dispatcher, every command that leaves the client is
inside the joint limits, the plan's joint speed and the workspace box, and anything that would not be
is refused before a single command is sent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from pipeline.robot.client import DobotClient
from pipeline.robot.codes import RobotMode
from pipeline.robot.dispatch import DispatchConfig, Dispatcher, prepare_poses
from pipeline.robot.feedback import Feedback
from pipeline.robot.model import LINK_NAMES, Q_MAX, Q_MIN, QD_MAX, Nova2Model
from pipeline.robot.plan import PlanConfig
from pipeline.robot.protocol import parse_request
from pipeline.robot.simulator import HOME_Q_RAD, SimController

from .helpers import free_host

CONFIG = DispatchConfig(plan=PlanConfig(joint_speed_frac=0.8, tcp_speed_max_m_s=0.4, gripper_dwell_s=0.05))
MODEL = Nova2Model()


class RecordingClient:
    """A controller stand-in on a virtual clock: records every command; the arm tracks the last ServoJ."""

    def __init__(self, q0):
        self.t = 0.0
        self.q = np.asarray(q0, dtype=np.float64).copy()
        self.mode = int(RobotMode.DISABLED)
        self.commands: list[tuple[str, np.ndarray | None]] = []

    def clock(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt

    @property
    def feedback_count(self) -> int:
        """A packet every 8 ms of virtual time, as the controller sends them."""
        return int(self.t / 0.008)

    def latest_feedback(self, max_age_s: float = 0.1) -> Feedback:
        return Feedback(robot_mode=self.mode, q_actual=tuple(np.rad2deg(self.q)))

    def enable(self) -> None:
        self.commands.append(("EnableRobot", None))
        self.mode = int(RobotMode.ENABLE)

    def servoj(self, q_deg, t: float = 0.03) -> int:
        self.commands.append(("ServoJ", np.deg2rad(np.asarray(q_deg, dtype=np.float64))))
        self.q = np.deg2rad(np.asarray(q_deg, dtype=np.float64))
        return len(self.commands)

    def tool_do_instant(self, index: int, on: bool) -> None:
        self.commands.append((f"ToolDOInstant({index},{int(on)})", None))

    def stop(self) -> None:
        self.commands.append(("Stop", None))


def down_pose(p, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = p
    return T


# A grasp in the reachable part of the table, then a few waypoints: most inside the workspace, some
# far (out of reach or out of the box), some a large jump from the previous one.
near = st.tuples(st.floats(0.30, 0.55), st.floats(-0.25, 0.25), st.floats(0.04, 0.30))
far = st.tuples(st.floats(-0.2, 0.95), st.floats(-0.8, 0.8), st.floats(-0.05, 0.9))
waypoint = st.tuples(st.one_of(near, near, near, far), st.floats(-1.5, 1.5))
trials = st.tuples(st.tuples(near, st.floats(-1.0, 1.0)), st.lists(waypoint, min_size=1, max_size=4),
                   st.sampled_from(["as-planned", "as-planned", "decimated", "stale-start"]))


def make_prepared(case, q0):
    (g, gyaw), wps, tamper = case
    grasp = down_pose(g, gyaw)
    traj = np.stack([grasp] + [down_pose(p, yaw) for p, yaw in wps])
    prepared = prepare_poses(grasp, traj, MODEL, q0, CONFIG, calibrated=True)
    if tamper == "decimated" and len(prepared.plan.q) > 6:  # 3x too fast, with the stale passing pre-flight
        p = prepared.plan
        q = p.q[::3]
        plan = dataclasses.replace(p, t=np.arange(len(q)) * CONFIG.servo_period_s, q=q, segment=p.segment[::3],
                                   T_world_tcp=MODEL.fk_batch(q), gripper_events=())
        prepared = dataclasses.replace(prepared, plan=plan)
    return prepared, tamper


def violations(stream: np.ndarray) -> list[str]:
    """Independent check of a joint command stream (S, 6)."""
    pc = CONFIG.plan_config
    out = []
    if np.any(stream > Q_MAX + 1e-9) or np.any(stream < Q_MIN - 1e-9):
        out.append("joint limits")
    if len(stream) > 1:
        dq = np.abs(np.diff(stream, axis=0)) / CONFIG.servo_period_s
        if np.any(dq > QD_MAX * pc.joint_speed_frac * (1 + 1e-6)):
            out.append("joint speed")
    lo, hi = np.asarray(pc.workspace_min_m), np.asarray(pc.workspace_max_m)
    for q in stream:
        poses = MODEL.link_poses(q)
        pts = np.array([poses[n][:3, 3] for n in (*LINK_NAMES[1:], "tcp")])
        if np.any(pts < lo - 1e-9) or np.any(pts > hi + 1e-9):
            out.append("workspace")
            break
    return out


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(trials)
def test_every_sent_command_is_inside_the_limits_or_nothing_is_sent(case):
    prepared, tamper = make_prepared(case, HOME_Q_RAD)
    q_robot = HOME_Q_RAD + (np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0]) if tamper == "stale-start" else 0.0)
    fake = RecordingClient(q_robot)
    record = Dispatcher(fake, MODEL, CONFIG, clock=fake.clock, sleep=fake.sleep).run(prepared, armed=True)
    sent = np.array([q for name, q in fake.commands if name == "ServoJ"]).reshape(-1, 6)
    event(f"{tamper}: {record.outcome}")
    would_send = prepared.plan.q
    if record.outcome == "refused":
        assert len(sent) == 0 and fake.commands == []
        if tamper == "as-planned":
            assert not prepared.preflight.ok
    else:
        assert record.outcome == "completed", record.reason
        assert prepared.preflight.ok
        assert violations(sent) == []
        np.testing.assert_allclose(sent[-1], prepared.plan.q[-1])
    if violations(would_send) or not prepared.preflight.ok or tamper == "stale-start":
        assert record.outcome == "refused"


@pytest.mark.parametrize("seed", [0, 1])
def test_commands_received_by_the_simulator_are_inside_the_limits(seed):
    """The same property over the real simulator for a couple of short random trials."""
    rng = np.random.default_rng(seed)
    g = (rng.uniform(0.35, 0.5), rng.uniform(-0.15, 0.15), rng.uniform(0.05, 0.15))
    wps = [((g[0] + rng.uniform(-0.05, 0.05), g[1] + rng.uniform(-0.1, 0.1), g[2] + rng.uniform(0.0, 0.1)),
            rng.uniform(-0.5, 0.5))]
    prepared, _ = make_prepared(((g, rng.uniform(-0.5, 0.5)), wps, "as-planned"), HOME_Q_RAD)
    assert prepared.preflight.ok, prepared.preflight.failures
    host = free_host()
    with SimController(host) as sim, DobotClient(host) as client:
        record = Dispatcher(client, MODEL, CONFIG).run(prepared, armed=True)
        sent = [np.deg2rad([float(a) for a in parse_request(txt).args]) for _, txt in sim.received()
                if txt.startswith("ServoJ")]
        assert not sim.state_snapshot().alarms
    assert record.outcome == "completed", record.reason
    stream = np.array(sent)
    assert violations(stream) == []
    np.testing.assert_allclose(stream, record.q_sent, atol=1e-5)
