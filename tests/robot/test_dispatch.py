"""Dispatch of a trial over loopback to the simulated controller: a full embedded trial closing the loop,
each refusal, a dropped link, an emergency stop with recovery, a tracking deviation, and the CLI."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest

from pipeline.core.config import PipelineConfig
from pipeline.execute.controller import execution_from_dispatch
from pipeline.robot.client import DobotClient
from pipeline.robot.dispatch import DispatchConfig, Dispatcher, dry_run_frames, prepare, prepare_poses
from pipeline.robot.model import Nova2Model
from pipeline.robot.plan import PlanConfig
from pipeline.robot.protocol import parse_request
from pipeline.robot.sim_loop import attach_tabletop
from pipeline.robot.simulator import HOME_Q_RAD, SimController

# A quick plan for the tests that are not about the trial itself (about 1.5 s of streaming), with the
# default monitoring: the 100 ms feedback watchdog and the 0.08 rad deviation limit.
FAST = DispatchConfig(plan=PlanConfig(joint_speed_frac=0.9, tcp_speed_max_m_s=0.5, gripper_dwell_s=0.1))
WATCHDOG = FAST
DEFAULT = DispatchConfig()


def down_pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


def servoj_sent(sim: SimController) -> list[np.ndarray]:
    """Joint targets (rad) of every ServoJ the simulator received, in order."""
    out = []
    for _, text in sim.received():
        req = parse_request(text)
        if req.key == "servoj":
            out.append(np.deg2rad([float(a) for a in req.args]))
    return out


def small_prepared(model, q0, config=FAST, calibrated=True):
    grasp = down_pose(0.40, 0.05, 0.08)
    s = np.linspace(0, 1, 8)[:, None]
    traj = np.stack([down_pose(0.40, 0.05 + 0.1 * a, 0.08 + 0.1 * a) for a in s[:, 0]])
    return prepare_poses(grasp, traj, model, q0, config, calibrated=calibrated)


@pytest.fixture(scope="module")
def model() -> Nova2Model:
    return Nova2Model()


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    """A stored embedded session, stages run up to execute. With N = 6, T = 24 the stack task at seed 9
    accepts rollout 0 and its xi* succeeds on the kinematic tabletop (seeds 0-11: only 7 and 9 do)."""
    from emboalign_viz.runner import run_headless

    cfg = PipelineConfig(task="stack", seed=9, n_rollouts=6, n_frames=24)
    summary = run_headless(cfg, store=tmp_path_factory.mktemp("store"), rerun=False)
    assert summary["accepted"] is not None and summary["success"] is True
    return summary["session"]


@pytest.fixture(scope="module")
def trial(session_dir):
    from emboalign_viz.app.restore import trial_from_session
    from emboalign_viz.store import Session

    t = trial_from_session(Session.load(session_dir))
    yield t
    t.close()


def test_full_trial_closes_the_loop_on_the_simulated_controller(trial, sim, client, model):
    grasp = trial.outputs["grasp"]
    follower = attach_tabletop(sim, trial.world, grasp)
    start = follower.pose().copy()
    prepared = prepare(trial, model, sim.state_snapshot().q_rad)
    assert prepared.preflight.ok, prepared.preflight.failures
    assert prepared.preflight.by_name("collision").detail.startswith("arm and gripper keep")
    assert prepared.summary[0].startswith(f"ServoJ x {len(prepared.plan.t)} over")
    t, frames = dry_run_frames(prepared, model, fps=30.0)
    assert len(t) == len(frames) and t[-1] == pytest.approx(prepared.plan.duration_s)
    np.testing.assert_allclose(frames[-1]["tcp"], prepared.plan.T_world_tcp[-1], atol=1e-6)

    record = Dispatcher(client, model, DEFAULT).run(prepared, armed=True)

    assert record.outcome == "completed", record.reason
    assert record.max_tracking_error_rad < 0.03
    assert len(record.t_sent) == len(prepared.plan.t) and len(record.t_feedback) > 3 * len(record.t_sent)
    assert [v for _, v in record.gripper_events] == [1, 0]
    sent = servoj_sent(sim)
    np.testing.assert_allclose(np.stack(sent), record.q_sent, atol=1e-5)  # 4-decimal degrees on the wire
    texts = [txt for _, txt in sim.received()]
    assert "ToolDOInstant(1,1)" in texts and "ToolDOInstant(1,0)" in texts
    assert not any(txt.startswith("ToolDO(") for txt in texts)
    np.testing.assert_allclose(sim.state_snapshot().q_rad, prepared.plan.q[-1], atol=1e-4)

    # The object followed the gripper while DO1 was on (live), and was let go at the open event.
    assert [e[1] for e in follower.events] == ["close", "open"] and "holds green_block" in follower.events[0][2]
    assert np.linalg.norm(follower.pose()[:3, 3] - start[:3, 3]) > 0.05 and not follower.held
    follower.detach()

    ex = execution_from_dispatch(trial, record, "simulated-controller", trial.world)
    assert ex.verdict.source == "simulated-controller"
    assert ex.verdict.success, ex.verdict.reason
    assert ex.verdict.details["dispatch"]["grasp_offset_m"] < 0.005
    g = trial.world.index(grasp.object_name)
    np.testing.assert_allclose(ex.record["tabletop"]["final_poses"][g][:3, 3], follower.pose()[:3, 3], atol=0.01)
    assert ex.record["planned_q"].shape == prepared.plan.q.shape and "xi_T_world_ee" in ex.record

    unjudged = execution_from_dispatch(trial, record, "real-robot")
    assert not unjudged.verdict.success and unjudged.verdict.details["judged"] is False
    assert unjudged.verdict.reason.startswith("not judged")


@pytest.mark.parametrize("case", ["not-armed", "preflight", "start-far"])
def test_refusals_send_nothing(sim, client, model, case):
    q0 = HOME_Q_RAD.copy()
    if case == "start-far":
        q0[0] += 0.3
    prepared = small_prepared(model, q0, calibrated=case != "preflight")
    assert prepared.preflight.ok == (case != "preflight")
    record = Dispatcher(client, model, FAST).run(prepared, armed=case != "not-armed")
    assert record.outcome == "refused"
    assert {"not-armed": "not armed", "preflight": "calibration", "start-far": "not at the plan's start"}[case] \
        in record.reason
    assert servoj_sent(sim) == [] and len(record.t_sent) == 0
    assert not [txt for _, txt in sim.received() if not txt.startswith(("RobotMode", "GetErrorID"))]


def _run_in_thread(dispatcher, prepared):
    box = {}
    th = threading.Thread(target=lambda: box.update(record=dispatcher.run(prepared, armed=True)), daemon=True)
    th.start()
    return th, box


def _wait_sent(sim, n, timeout=3.0):
    deadline = time.monotonic() + timeout
    while len(servoj_sent(sim)) < n:
        assert time.monotonic() < deadline, "the dispatch did not start streaming"
        time.sleep(0.005)


@pytest.mark.parametrize("link", ["dashboard", "feedback"])
def test_link_drop_mid_trajectory_is_lost_connection_and_the_arm_halts(sim, client, model, link):
    prepared = small_prepared(model, HOME_Q_RAD)
    assert WATCHDOG.feedback_timeout_s == 0.1 and WATCHDOG.max_tracking_error_rad == 0.08
    th, box = _run_in_thread(Dispatcher(client, model, WATCHDOG), prepared)
    _wait_sent(sim, 15)
    with sim._lock:  # close the controller's side of the link
        conns = list(sim._dash_conns if link == "dashboard" else sim._fb_conns)
    t_drop = time.monotonic()
    for c in conns:
        c.shutdown(socket.SHUT_RDWR)
    th.join(5.0)
    assert not th.is_alive()
    assert time.monotonic() - t_drop < 2.0  # generous: the next ServoJ finds it closed, or 0.1 s without feedback
    record = box["record"]
    assert record.outcome == "lost-connection", record.reason
    assert ("dashboard" if link == "dashboard" else "feedback") in record.reason
    assert len(record.t_sent) < len(prepared.plan.t)
    snap = sim.state_snapshot()
    time.sleep(0.1)
    assert not snap.moving and snap.queue_length == 0
    np.testing.assert_allclose(sim.state_snapshot().q_rad, snap.q_rad)


def test_emergency_stop_mid_trajectory_then_recovery_and_a_second_dispatch(sim, client, model):
    dispatcher = Dispatcher(client, model, FAST)
    prepared = small_prepared(model, HOME_Q_RAD)
    th, box = _run_in_thread(dispatcher, prepared)
    _wait_sent(sim, 15)
    threading.Thread(target=dispatcher.emergency_stop).start()
    th.join(3.0)
    record = box["record"]
    assert record.outcome == "stopped" and "emergency stop" in record.reason
    snap = sim.state_snapshot()
    assert snap.estop and snap.robot_mode == 9 and not snap.moving
    assert len(record.t_sent) < len(prepared.plan.t)

    client.emergency_stop(False)
    client.clear_error()
    client.enable()
    q_now = client.latest_feedback().q_actual_rad
    again = small_prepared(model, q_now)
    assert again.preflight.ok, again.preflight.failures
    record2 = dispatcher.run(again, armed=True)
    assert record2.outcome == "completed", record2.reason
    np.testing.assert_allclose(sim.state_snapshot().q_rad, again.plan.q[-1], atol=1e-4)


def test_operator_stop_and_cancel(sim, client, model):
    dispatcher = Dispatcher(client, model, FAST)
    prepared = small_prepared(model, HOME_Q_RAD)
    th, box = _run_in_thread(dispatcher, prepared)
    _wait_sent(sim, 10)
    t_stop = time.monotonic()
    dispatcher.stop()
    th.join(3.0)
    assert box["record"].outcome == "stopped" and time.monotonic() - t_stop < 0.5
    texts = [txt for _, txt in sim.received()]
    assert "Stop()" in texts
    assert not any(txt.startswith("ServoJ") for txt in texts[texts.index("Stop()"):])  # nothing after the Stop
    assert not sim.state_snapshot().moving

    cancel = threading.Event()
    again = small_prepared(model, client.latest_feedback().q_actual_rad)
    threading.Timer(0.3, cancel.set).start()
    record = dispatcher.run(again, armed=True, cancel=cancel)
    assert record.outcome == "stopped" and record.reason == "cancelled"


class LaggingSim(SimController):
    """A controller whose arm moves at 40 % of the commanded rate (a test-only lag)."""

    def _step(self, dt: float) -> None:
        super()._step(0.4 * dt)


def test_tracking_deviation_stops_the_arm(host, model):
    with LaggingSim(host) as sim, DobotClient(host) as client:
        prepared = small_prepared(model, HOME_Q_RAD)
        record = Dispatcher(client, model, FAST).run(prepared, armed=True)
        assert record.outcome == "deviation", record.reason
        assert "tracking error" in record.reason and record.max_tracking_error_rad > FAST.max_tracking_error_rad
        assert "Stop()" in [txt for _, txt in sim.received()]
        assert len(record.t_sent) < len(prepared.plan.t)
        time.sleep(0.05)
        assert not sim.state_snapshot().moving


def test_dispatch_cli_on_a_stored_session(session_dir, sim, capsys, monkeypatch):
    from emboalign_viz.cli.main import main
    from emboalign_viz.store import Session
    from pipeline.robot import dispatch as dp

    assert dp.DispatchConfig() == DEFAULT  # the CLI streams from its own process with the default limits

    assert main(["dispatch", session_dir, "--host", sim.host, "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    dry = json.loads(out[-1])
    assert dry["preflight"]["ok"] and dry["outcome"] is None and dry["source"] == "simulated-controller"
    assert any(line.startswith("  [ok] collision") for line in out)
    assert servoj_sent(sim) == []

    assert main(["dispatch", session_dir, "--host", sim.host, "--arm", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["outcome"] == "completed" and result["verdict"]["source"] == "simulated-controller"
    assert result["verdict"]["success"] is True
    session = Session.load(session_dir)
    rec = session.latest_record("execute", "done")
    assert rec.version == result["execute_version"] == 2 and rec.backend == f"dobot:{sim.host}"
    ex = session.load_output("execute")
    assert ex.verdict.source == "simulated-controller" and ex.record["outcome"] == "completed"
    assert session.manifest["verdicts"][-1]["source"] == "simulated-controller"


def test_robot_sim_cli_calls_the_simulator(monkeypatch):
    import pipeline.robot.simulator as simulator
    from emboalign_viz.cli.main import main

    calls = []
    monkeypatch.setattr(simulator, "robot_sim_main", lambda *a: calls.append(a) or 0)
    assert main(["robot-sim", "--host", "127.0.0.5", "--dashboard-port", "1234"]) == 0
    assert calls == [("127.0.0.5", 1234, 30004)]
