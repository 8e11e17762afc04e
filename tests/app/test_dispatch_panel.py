"""The Robot tab: connect, hold, pre-flight, dry run, confirm and dispatch to the simulated controller."""

from __future__ import annotations

import time

import numpy as np
import pytest

from emboalign_viz.app.server import ClientView, serve
from emboalign_viz.app.state import AppState
from emboalign_viz.store.sessions import SessionStore
from pipeline.core.config import PipelineConfig
from pipeline.graph.trial import Trial
from pipeline.robot.dispatch import DispatchConfig
from pipeline.sim import make_world
from tests.app.synthetic_trial import wait_for

CFG = PipelineConfig(n_rollouts=6, n_frames=24, seed=9)  # at N = 6, T = 24 stack seed 9 accepts a rollout whose xi* succeeds


@pytest.fixture(scope="module")
def optimized_trial():
    """A real embedded trial (stack, seed 3) run up to optimize, shared by the tests (read-only)."""
    trial = Trial(CFG, world=make_world(CFG.task, CFG.seed, CFG.width, CFG.height))
    for s in ("observation", "keypoints", "constraints", "rollouts", "plausibility", "tracking", "depth",
              "selection", "grasp", "retarget", "optimize"):
        rec = trial.run_stage(s)
        assert rec.state in ("done", "reused"), (s, rec)
    yield trial
    trial.close()


@pytest.fixture
def robot_app(tmp_path, server, optimized_trial):
    session = SessionStore(tmp_path / "store").create(CFG, "stack", task=CFG.task)
    state = AppState(optimized_trial, session)
    apps = []

    def build(token=None):
        app = serve(state, server, url="", dispatch_token=token)
        # The panel's flow is under test here; the 100 ms feedback watchdog is tested in tests/robot
        # and the 0.08 rad deviation limit (an app, a viser server and a controller in one busy test
        # process can miss them).
        app.robot.config = DispatchConfig(feedback_timeout_s=0.5, max_tracking_error_rad=0.3)
        apps.append(app)
        return app

    yield build
    for app in apps:
        app._stop.set()
        app.robot.close()
    state._closed = False
    state.close()


def click(button) -> None:
    button.value = True


def test_before_connecting_only_the_preflight_and_dry_run_work(robot_app):
    app = robot_app()
    view = app.view_for_server()
    panel = view.robot
    assert "not connected" in panel.status.content
    assert panel.dispatch_button.disabled and not panel.stop_button.visible
    click(panel.preflight_button)
    prepared = app.robot.prepared
    assert prepared is not None
    names = [c.name for c in prepared.preflight.checks]
    assert {"ik", "joint-limits", "workspace", "table", "collision", "start", "calibration"} <= set(names)
    assert "| ik |" in panel.preflight.content
    # The arm is drawn into the camera image for the calibration check.
    assert panel.calibration.visible and panel.calibration.image.shape[:2] == (CFG.height, CFG.width)
    # Dispatch stays disabled without a connection, whatever the pre-flight said.
    assert panel.dispatch_button.disabled
    assert panel.dry_run(fps=10.0, block=True)
    assert panel._dry is not None and np.allclose(panel._dry.q, prepared.plan.q[-1], atol=1e-6)


def test_hold_preflight_confirm_dispatch_and_store(robot_app):
    app = robot_app()
    view = app.view_for_server()
    other = ClientView(app, app.server, -2)  # a second browser
    panel, p2 = view.robot, other.robot
    click(panel.sim_button)
    assert app.robot.client is not None and app.robot.holder == view.client_id
    assert wait_for(lambda: app.robot.feedback() is not None, 5)
    panel.update()
    p2.update()
    assert "held by **this browser**" in panel.status.content and "another browser" in p2.status.content
    assert panel.stop_button.visible and panel.estop_button.visible and p2.stop_button.visible
    # The second browser can neither take the robot nor dispatch.
    assert not p2.connect() and "another browser holds the robot" in p2.message.content
    assert panel.run_preflight(), panel.preflight.content
    assert not panel.dispatch_button.disabled
    p2.update()
    assert p2.dispatch_button.disabled
    ok, msg = app.robot.dispatch(other.client_id)
    assert not ok and "another browser" in msg
    # Confirm: the dialog lists what will be sent; Send dispatches.
    assert panel.confirm() and panel.modal is not None
    assert any("ServoJ" in line for line in app.robot.prepared.summary)
    n_exec = len([r for r in app.state.session.records("execute") if r.state == "done"])
    click(panel.send_button)
    assert wait_for(lambda: not app.robot.dispatching and app.robot.last_record is not None, 120)
    rec = app.robot.last_record
    assert rec.outcome == "completed", rec.reason
    assert len(rec.q_sent) > 10 and float(np.max(rec.tracking_error_rad)) < 0.3  # the limit set above
    assert app.state.wait_idle(30)
    assert wait_for(lambda: len([r for r in app.state.session.records("execute") if r.state == "done"]) == n_exec + 1, 10)
    stored = app.state.session.latest_record("execute", "done")
    assert stored.backend.startswith("dobot:127.0.1.")
    verdicts = app.state.session.verdicts()
    assert verdicts and verdicts[-1].source == "simulated-controller"
    ex = app.state.session.load_output("execute")
    assert "q_feedback" in ex.record or "feedback" in str(ex.record.keys())
    # On the simulated controller the grasped object was carried by the gripper, and the scene shows it.
    f = app.robot.follower
    assert f is not None and [e[1] for e in f.events][:1] == ["close"], f.events
    world = app.state.trial.world
    start = world.initial_poses()[world.index(f.object_name)][:3, 3]
    assert np.linalg.norm(f.pose()[:3, 3] - start) > 0.02
    app.live_robot._changed("status")
    assert app.live_robot._object is not None
    assert np.allclose(app.live_robot._object[1].position, f.pose()[:3, 3])
    other.remove()


def test_stop_from_any_browser_and_token_when_reachable(robot_app):
    app = robot_app(token="c0ffee")
    view = app.view_for_server()
    other = ClientView(app, app.server, -2)
    assert view.robot.token.visible
    ok, _ = app.robot.start_simulator(view.client_id)
    assert ok and wait_for(lambda: app.robot.feedback() is not None, 5)
    assert view.robot.run_preflight()
    ok, msg = app.robot.dispatch(view.client_id, token="wrong")
    assert not ok and "token" in msg
    ok, msg = app.robot.dispatch(view.client_id, token="c0ffee")
    assert ok, msg
    time.sleep(0.3)
    click(other.robot.stop_button)  # another browser may always stop the robot
    assert wait_for(lambda: not app.robot.dispatching, 10)
    assert app.robot.last_record.outcome in ("stopped", "controller-error"), app.robot.last_record
    # The holder's browser leaves: the robot is released.
    app.robot.client_left(view.client_id)
    assert app.robot.client is None and app.robot.holder is None
    other.remove()


def test_a_robot_setup_moves_the_base_and_narrows_the_limits_of_the_next_preflight(robot_app, tmp_path):
    from pipeline.robot.setup import load_robot_setup

    app = robot_app()
    view = app.view_for_server()
    click(view.robot.preflight_button)
    before = app.robot.prepared
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[base]\npose = [0.05, 0.0, 0.0]\n\n[joint_limits]\n"
                   "min_deg = [-350, -180, -156, -360, -360, -360]\nmax_deg = [350, 180, 156, 360, 360, 360]\n")
    setup = load_robot_setup(cfg)
    ok, msg = view.robot._use_setup(setup)
    assert ok and "base" in msg and app.robot.prepared is None
    click(view.robot.preflight_button)
    after = app.robot.prepared
    np.testing.assert_allclose(after.plan.T_world_base, setup.T_world_base)
    # The same TCP poses from a base 5 cm along x: other joints.
    n = min(len(after.plan.q), len(before.plan.q))
    assert np.max(np.abs(after.plan.q[:n] - before.plan.q[:n])) > 0.01
    names = [c.name for c in after.preflight.checks]
    assert "setup-joint-limits" in names and "setup-joint-limits" not in [c.name for c in before.preflight.checks]
