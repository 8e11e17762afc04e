"""Time parametrisation with acceleration limits: TOPP-RA against a closed-form trapezoid, the limits on
the joint stream the Dispatcher actually sends, the simulated arm's acceleration model, and the
joint-acceleration pre-flight refusal."""

from __future__ import annotations

import dataclasses

import numpy as np

from pipeline.robot.client import DobotClient
from pipeline.robot.dispatch import DispatchConfig, Dispatcher, prepare_poses
from pipeline.robot.model import QD_MAX
from pipeline.robot.plan import PlanConfig, build_program, plan, preflight
from pipeline.robot.protocol import parse_request
from pipeline.robot.simulator import HOME_Q_RAD, SimController
from pipeline.robot.simulator.controller import ControllerState
from pipeline.robot.simulator.motion import SERVO_QDD_MAX, QueuedCommand
from pipeline.robot.timing import TOPP_MARGIN, Hold, Move, parametrise, stream_kinematics
from tests.robot.test_plan import down_pose, model  # noqa: F401  (model: the module-scoped fixture)

PERIOD = 0.03




def rates(q: np.ndarray, period: float = PERIOD):
    """Independent finite differences of a stream (K, 6) that starts and ends at rest: velocity (K+1, 6),
    acceleration (K, 6), jerk (K+1, 6)."""
    padded = np.concatenate([q[:1], q[:1], q, q[-1:], q[-1:]])
    v = np.diff(padded, axis=0) / period
    a = np.diff(v, axis=0) / period
    return v[1:-1], a[1:-1], np.diff(a, axis=0) / period


def test_a_joint_line_takes_about_the_time_optimal_trapezoid(model):
    limits = PlanConfig().kinematic_limits
    q0 = HOME_Q_RAD.copy()
    q1 = q0 + np.array([0, 0, 0, 0, 0, 2.0])  # joint6 alone turns the TCP about its own z: no TCP speed
    timed = parametrise(model, [Move(np.stack([q0, q1]), 0), Hold(q1, 1, 0.3)], limits, PERIOD)
    v, a = limits.qd[5], limits.qdd[5]
    optimal = 2.0 / v + v / a  # accelerate to v, cruise, brake: 2.70 s
    at_margin = 2.0 / (TOPP_MARGIN * v) + v / a  # TOPP-RA plans to 97 % of each limit: 2.75 s
    moving = timed.starts[1]
    assert optimal <= moving <= 1.05 * at_margin
    np.testing.assert_allclose(np.diff(timed.t), PERIOD)
    np.testing.assert_allclose(timed.q[0], q0)
    np.testing.assert_allclose(timed.q[-1], q1, atol=1e-9)
    assert timed.t[-1] >= moving + 0.3 - 1e-9 and list(np.unique(timed.segment)) == [0, 1]
    qd, qdd, _ = rates(timed.q)
    assert np.abs(qd).max() <= v * (1 + 1e-9) and np.abs(qd).max() > 0.9 * v
    assert np.abs(qdd).max() <= a * (1 + 1e-9) and np.abs(qdd).max() > 0.9 * a


def test_plan_stays_within_velocity_acceleration_and_tcp_speed(model):
    s = np.linspace(0, 1, 30)
    traj = np.stack([down_pose(0.45 - 0.05 * x, 0.10 * x, 0.05 + 0.15 * x) for x in s])
    p = plan(build_program(down_pose(0.45, 0.0, 0.05), traj), model, HOME_Q_RAD)
    cfg = PlanConfig()
    qd, qdd, _ = rates(p.q)
    assert np.all(np.abs(qd) <= cfg.joint_speed_limits * (1 + 1e-9))
    assert np.all(np.abs(qdd) <= cfg.joint_accel_limits * (1 + 1e-9))
    assert np.abs(qdd).max() > 0.9 * cfg.joint_accel_limits.max()  # the acceleration limit binds somewhere
    tcp = np.linalg.norm(np.diff(p.T_world_tcp[:, :3, 3], axis=0), axis=1) / PERIOD
    assert tcp.max() <= cfg.tcp_speed_max_m_s * (1 + 1e-9) and tcp.max() > 0.9 * cfg.tcp_speed_max_m_s
    k = stream_kinematics(p.q, PERIOD, model)
    np.testing.assert_allclose(k.qdd[1:-1], qdd)
    np.testing.assert_allclose(k.tcp_speed, tcp)


def test_the_stream_the_dispatcher_sends_respects_the_limits(host, model):
    """Over the simulated controller: the ServoJ targets as received, from the arm at rest at the plan's
    start to rest at its end."""
    config = DispatchConfig(plan=PlanConfig(gripper_dwell_s=0.1), feedback_timeout_s=0.5)
    pc = config.plan_config
    grasp = down_pose(0.40, 0.05, 0.08)
    traj = np.stack([down_pose(0.40, 0.05 + 0.08 * x, 0.08 + 0.08 * x) for x in np.linspace(0, 1, 8)])
    prepared = prepare_poses(grasp, traj, model, HOME_Q_RAD, config, calibrated=True)
    assert prepared.preflight.ok, prepared.preflight.failures
    with SimController(host) as sim, DobotClient(host) as client:
        record = Dispatcher(client, model, config).run(prepared, armed=True)
        sent = np.array([np.deg2rad([float(a) for a in parse_request(txt).args]) for _, txt in sim.received()
                         if txt.startswith("ServoJ")])
    assert record.outcome == "completed", record.reason
    np.testing.assert_allclose(sent[0], HOME_Q_RAD, atol=1e-6)  # no lead-in: the arm was at the start
    qd, qdd, jerk = rates(sent)
    tol = 1 + 1e-4  # the wire carries degrees with 6 decimals
    assert np.all(np.abs(qd) <= pc.joint_speed_limits * tol), np.abs(qd).max(0)
    assert np.all(np.abs(qdd) <= pc.joint_accel_limits * tol), np.abs(qdd).max(0)
    tcp = np.linalg.norm(np.diff(model.fk_batch(sent)[:, :3, 3], axis=0), axis=1) / PERIOD
    assert tcp.max() <= pc.tcp_speed_max_m_s * tol
    # Jerk is not a planned limit; bounded acceleration only caps it at 2 a_max per period.
    assert np.abs(jerk).max() <= 2 * pc.joint_accel_limits.max() / PERIOD * tol
    # Completed: the simulated arm, accelerating at most SERVO_QDD_MAX, stayed within the dispatcher's
    # tracking tolerance all along (the margin it keeps depends on the test machine's thread scheduling).


def _servo_run(st: ControllerState, targets: np.ndarray, dt: float = 0.008, tail_s: float = 1.0):
    """Feed ServoJ targets (S, 6) every PERIOD while stepping the controller by dt; returns per tick the
    time, the arm's joints and velocity, the joint error against the latest target sent and against the
    controller's own reference (the targets interpolated over each ServoJ's t)."""
    t, sent, out = 0.0, 0, []
    while sent < len(targets) or t < len(targets) * PERIOD + tail_s:
        while sent < len(targets) and sent * PERIOD <= t + 1e-12:
            st.next_id += 1
            st.queue.append(QueuedCommand(st.next_id, "servoj", q=targets[sent].copy(), t=PERIOD))
            sent += 1
        st.step(dt)
        t += dt
        out.append((t, st.q.copy(), st.qd.copy(), np.abs(targets[sent - 1] - st.q).max(),
                    np.abs(st.q_ref - st.q).max()))
    return out


def _controller(model) -> ControllerState:
    st = ControllerState(model, HOME_Q_RAD, powered=True)
    st.enabled = True
    return st


def test_simulated_arm_accelerates_at_most_its_limit_and_lags_an_abrupt_stream(model):
    # From rest straight to 2 rad/s on joint1 (under the 2.36 rad/s overspeed alarm) for 0.6 s, then stop dead.
    n = 20
    targets = HOME_Q_RAD + np.outer(np.arange(1, n + 1) * 2.0 * PERIOD, np.eye(6)[0])
    st = _controller(model)
    ticks = _servo_run(st, targets)
    qd = np.array([x[2] for x in ticks])
    acc = np.abs(np.diff(qd, axis=0)) / 0.008
    assert acc.max() <= SERVO_QDD_MAX.max() * (1 + 1e-9)
    assert max(x[3] for x in ticks) > 0.08  # what the dispatcher's tracking watch sees: it would stop
    assert max(x[4] for x in ticks) > 0.05
    assert not st.alarms and not st.tracking and st.mode() == 5
    np.testing.assert_allclose(st.q, targets[-1], atol=1e-9)  # it catches up and settles on the last target


def test_simulated_arm_tracks_a_stream_within_its_limit(model):
    # A trapezoid on joint2 at the plan's limits (1.18 rad/s, 1.18 rad/s^2) from rest to rest.
    v, a = PlanConfig().joint_speed_limits[1], PlanConfig().joint_accel_limits[1]
    t = np.arange(1, 120) * PERIOD
    t_acc = v / a
    T = 2 * t_acc + 0.5
    pos = np.where(t < t_acc, 0.5 * a * t ** 2,
                   np.where(t < T - t_acc, 0.5 * a * t_acc ** 2 + v * (t - t_acc),
                            v * (T - t_acc) - 0.5 * a * np.clip(T - t, 0, None) ** 2))
    targets = HOME_Q_RAD + np.outer(pos, np.eye(6)[1])
    st = _controller(model)
    ticks = _servo_run(st, targets)
    assert max(x[3] for x in ticks) < 0.04  # about one servo period of motion behind the latest target
    assert max(x[4] for x in ticks) < 1e-3  # and on the reference the controller interpolates
    np.testing.assert_allclose(st.q, targets[-1], atol=1e-9)
    assert st.mode() == 5


def test_joint_acceleration_refused_on_a_hand_made_plan(model):
    base = plan(build_program(down_pose(0.45, 0.0, 0.05), down_pose(0.45, 0.0, 0.10)[None]), model, HOME_Q_RAD)
    q = np.repeat(HOME_Q_RAD[None], 12, 0)
    q[:, 0] += 0.02 * np.arange(12)  # 0.667 rad/s from the first step: within the speed limit, not the ramp
    hand = dataclasses.replace(base, t=np.arange(12) * PERIOD, q=q, T_world_tcp=model.fk_batch(q),
                               segment=np.zeros(12, dtype=int))
    pf = preflight(hand, model, PlanConfig(), HOME_Q_RAD, calibrated=True)
    assert pf.by_name("joint-speed").ok and pf.by_name("jumps").ok
    c = pf.by_name("joint-acceleration")
    assert not c.ok and c.waypoint == 0
    assert ("sample 0 (t = 0.00 s, segment 'approach'): joint1 accelerates at 22.222 rad/s^2, limit 1.178 rad/s^2 "
            "(2 samples too abrupt, the arm at rest before and after the plan)") in c.detail
    assert preflight(base, model, PlanConfig(), HOME_Q_RAD, calibrated=True).by_name("joint-acceleration").ok
    lenient = PlanConfig(joint_accel_frac=20.0)  # 47 rad/s^2 would allow it
    assert preflight(hand, model, lenient, HOME_Q_RAD, calibrated=True).by_name("joint-acceleration").ok
    assert np.all(lenient.joint_accel_limits == 20.0 * QD_MAX)
