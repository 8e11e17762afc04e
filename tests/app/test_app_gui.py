"""The app driven through its GUI handles on a real headless ViserServer (no browser)."""

from __future__ import annotations

import io

import numpy as np
import pytest

from emboalign_viz.app import launch
from emboalign_viz.app.panels.rollouts import option_label, rollout_rows
from emboalign_viz.app.panels.scene import CLOUD, SHORTCUTS
from emboalign_viz.app.restore import trial_from_session
from emboalign_viz.app.server import ClientView
from emboalign_viz.store.sessions import SessionStore
from pipeline.core.types import STAGES
from tests.app.synthetic_trial import SyntheticTrial, wait_for


def click(button) -> None:
    button.value = True  # viser runs on_click synchronously in this thread


def press_next_until_done(view, state, limit: int = 20) -> int:
    presses = 0
    while state.trial.next_stage() is not None and presses < limit:
        click(view.stages.next_button)
        assert state.wait_idle(30)
        presses += 1
    return presses


def test_stage_bar_lists_every_stage_not_run(make_app):
    app = make_app()
    view = app.view_for_server()
    table = view.stages.table.content
    for title in ("Observation", "Keypoints", "Constraints", "Rollouts", "Plausibility", "Tracking",
                  "Depth and lifting", "Selection", "Grasp", "Retarget", "Optimize", "Execute"):
        assert f"| {title} | ○ not run" in table
    assert view.stages.cancel_button.disabled


def test_next_step_runs_one_stage_at_a_time_and_shows_backend(make_app, server):
    app = make_app()
    view = app.view_for_server()
    state = app.state
    click(view.stages.next_button)
    assert state.wait_idle(10)
    assert state.trial.state("observation") == "done"
    assert state.trial.state("keypoints") == "not-run"
    assert "| Observation | ✓ done | `embedded:sim-tabletop` |" in view.stages.table.content
    # The observation cloud is in the shared scene, and the camera looks at the workspace.
    cloud = server.scene.get_handle_by_name(CLOUD) if hasattr(server.scene, "get_handle_by_name") else None
    assert app.shared.cloud is not None and app.shared.cloud.points.shape[1] == 3
    if cloud is not None:
        assert cloud is app.shared.cloud
    look = np.asarray(server.initial_camera.look_at)
    assert np.all(np.isfinite(look))
    presses = press_next_until_done(view, state)
    assert presses == len(STAGES) - 1
    assert all(state.trial.state(s) == "done" for s in STAGES)
    assert view.stages.next_button.disabled and view.stages.all_button.disabled
    assert app.shared._drawn.keys() >= {"kp", "grasp"}
    # xi0 and xi* are drawn per browser (each toggles its own layers), with their labels.
    assert view.scene._plan_drawn.keys() == {"xi0", "xi_opt"}
    assert view.scene.labels.handles["xi0"].text == "xi0" and view.scene.labels.handles["xi_opt"].text == "xi*"


def test_run_all_then_rerun_from_here(make_app):
    app = make_app()
    view = app.view_for_server()
    state = app.state
    click(view.stages.all_button)
    assert state.wait_idle(30)
    assert all(state.trial.state(s) == "done" for s in STAGES)
    versions = {s: state.trial.records[s].version for s in STAGES}
    view.stages.stage_pick.value = "Selection"
    click(view.stages.rerun_button)
    assert state.wait_idle(30)
    for s in STAGES:
        rec = state.trial.records[s]
        if STAGES.index(s) < STAGES.index("selection"):
            assert rec.state == "reused" and rec.version == versions[s]
        else:
            assert rec.state == "done" and rec.version == versions[s] + 1
    assert "↺ reused" in view.stages.table.content


def test_running_stage_shows_progress_and_cancel_stops_it(make_app):
    trial = SyntheticTrial(slow_stage="rollouts")
    app = make_app(trial)
    view = app.view_for_server()
    state = app.state
    click(view.stages.all_button)
    assert trial.started.wait(10)
    assert wait_for(lambda: "▶ running" in view.stages.table.content)
    assert state.busy and not view.stages.cancel_button.disabled
    assert view.stages.progress.visible
    # A second job is refused while one runs; the callback returns at once.
    click(view.stages.next_button)
    assert "busy" in view.stages.message.content
    click(view.stages.cancel_button)
    assert state.wait_idle(10)
    assert state.trial.state("rollouts") == "cancelled"
    assert "■ cancelled" in view.stages.table.content
    assert state.trial.state("plausibility") == "not-run"


def test_failed_stage_shows_its_error(make_app):
    app = make_app(SyntheticTrial(fail_stage="grasp"))
    view = app.view_for_server()
    click(view.stages.all_button)
    assert app.state.wait_idle(30)
    assert "✗ failed" in view.stages.table.content
    assert "Synthetic failure in grasp." in view.stages.table.content
    assert "RuntimeError" not in view.stages.table.content  # errors read as sentences


def test_rollouts_gallery_decisions_and_evidence(make_app):
    app = make_app()
    view = app.view_for_server()
    state = app.state
    click(view.stages.all_button)
    assert state.wait_idle(30)
    panel = view.rollouts
    assert panel.gallery.visible and panel.gallery.image.shape[2] == 3
    rows = rollout_rows(state)
    assert [r.rollout for r in rows] == [0, 2, 1]  # rank order
    # The accepted rollout is selected by default.
    assert state.selected_rollout(-1) == 2
    assert "Rollout 2: accepted" in panel.decision.content
    # Select the rejected one: the reason in words and numbers, the violated constraint and timesteps.
    panel.select.value = option_label(rows[0])
    assert state.client(-1).rollout == 0
    text = panel.decision.content
    assert "Rollout 0: rejected" in text and "cost 0.01 > eps 0.002" in text
    assert "`above` | 4–5 |" in text
    assert "5.00× eps" in text
    # Evidence: depth fit, rigid fit, first-frame/camera-motion, per-point tracking.
    ev = panel.evidence.content
    assert "Depth fit" in ev and "residual RMSE **2.00 mm**" in ev
    assert "Rigid fit" in ev and "First frame" in ev and "camera motion" in ev
    assert "| kp | fb err @t (px)" in ev
    assert panel.residual.visible
    # The frame at a violating timestep is flagged; the scene's tracks exist for this client.
    view.time.slider.value = 4
    assert state.client(-1).frame == 4
    assert "violates above" in panel.frame_image.label
    assert view.scene.tracks is not None and view.scene.now is not None
    red = np.asarray(view.scene.now.colors)[0]
    assert tuple(red) == (255, 30, 30)
    view.time.slider.value = 1
    assert "violates" not in panel.frame_image.label


def test_time_slider_play_speed_and_shortcuts(make_app):
    app = make_app()
    app._stop.set()  # drive playback by hand only: the app's own playback thread would race the test
    view = app.view_for_server()
    state = app.state
    click(view.stages.all_button)
    assert state.wait_idle(30)
    tc = view.time
    assert tc.slider.max == 5
    tc.actions["Next frame"]()
    assert state.client(-1).frame == 1 and tc.slider.value == 1
    tc.actions["Previous frame"]()
    tc.actions["Previous frame"]()
    assert state.client(-1).frame == 5  # wraps
    tc.actions["First frame"]()
    assert state.client(-1).frame == 0
    view.time.speed.value = "4x"  # button group: assigning a value clicks it
    assert state.client(-1).speed == 4.0
    tc.actions["Slower"]()
    assert state.client(-1).speed == 2.0
    click(tc.play_button)
    assert state.client(-1).playing and tc.play_button.label == "Pause"
    tc.tick(0.25, fps=8.0)  # 0.25 s at 8 fps x 2 = 4 frames
    assert state.client(-1).frame == 4
    tc.actions["Play / pause"]()
    assert not state.client(-1).playing
    # The scene overlays followed: the gripper sits at xi*'s pose at frame 4.
    opt = state.output("optimize").trajectory.T_world_ee
    assert np.allclose(view.scene.gripper_frame.position, opt[4][:3, 3])
    # Shortcuts are registered (space, arrows, ...) and listed in the help overlay.
    keys = {k for _, k, _ in SHORTCUTS}
    assert {"space", "arrowleft", "arrowright"} <= keys
    assert len(tc.commands) == len(SHORTCUTS)
    tc.actions["Next rollout"]()
    assert state.selected_rollout(-1) == 1  # after 2 in rank order (0, 2, 1)


def test_copy_link_and_rerun_command(make_app):
    app = make_app(recording="primary")
    view = app.view_for_server()
    click(view.stages.all_button)
    assert app.state.wait_idle(30)
    view.time.slider.value = 3
    view.rollouts.select.value = option_label(rollout_rows(app.state)[0])
    click(view.link_button)
    text = view.link_text.value
    assert text.startswith("emboalign-viz open ") and "--rollout 0 --frame 3" in text
    assert str(app.state.session.path) in text
    assert "rerun " in view.rerun_text.content and "recording.rrd" in view.rerun_text.content


def test_two_clients_keep_their_own_selection_and_frame(make_app, server):
    app = make_app()
    a = app.view_for_server()
    b = ClientView(app, server, -2)  # a second stand-in client on the same server
    click(a.stages.all_button)
    assert app.state.wait_idle(30)
    a.time.slider.value = 2
    b.time.slider.value = 5
    a.select_rollout(0)
    assert app.state.client(-1).frame == 2 and app.state.client(-2).frame == 5
    assert app.state.selected_rollout(-1) == 0 and app.state.selected_rollout(-2) == 2
    # Both see the same session data.
    assert a.stages.table.content == b.stages.table.content


def test_trial_from_session_reopens_done_stages_and_leaves_the_rest_not_run(make_app, tmp_path):
    app = make_app()
    view = app.view_for_server()
    for _ in range(8):  # observation .. selection
        click(view.stages.next_button)
        assert app.state.wait_idle(30)
    session = app.state.session
    reopened = trial_from_session(session)
    for s in STAGES[:8]:
        assert reopened.state(s) == "done", s
    for s in STAGES[8:]:
        assert reopened.state(s) == "not-run", s
    assert reopened.next_stage() == "grasp"
    sel = reopened.outputs["selection"].selection
    assert sel.accepted == 2
    assert np.array_equal(reopened.outputs["keypoints"].xyz, app.state.trial.outputs["keypoints"].xyz)
    reopened.close()


def test_trial_from_session_shows_a_failed_stage(make_app):
    app = make_app(SyntheticTrial(fail_stage="tracking"))
    view = app.view_for_server()
    click(view.stages.all_button)
    assert app.state.wait_idle(30)
    reopened = trial_from_session(app.state.session)
    assert reopened.state("plausibility") == "done"
    assert reopened.state("tracking") == "failed"
    assert "Synthetic failure in tracking." == reopened.records["tracking"].error
    assert reopened.state("depth") == "not-run"
    reopened.close()


def test_busy_port_is_an_error_and_public_host_warns(server, capsys):
    with pytest.raises(launch.PortBusy, match=f"port {server.get_port()} on 127.0.0.1 is busy"):
        launch.check_port("127.0.0.1", server.get_port())
    out = io.StringIO()
    with pytest.warns(UserWarning, match="anyone who can reach this port"):
        s2, url = launch.start_server("0.0.0.0", 0, out=out)
    try:
        assert "warning: binding 0.0.0.0" in out.getvalue()
        assert url.startswith("http://127.0.0.1:")
    finally:
        s2.stop()


def test_session_picker_opens_a_stored_session(make_app, tmp_path):
    built = make_app()
    built.view_for_server().stages.all_button.value = True
    assert built.state.wait_idle(30)
    root = built.state.session.path.parent
    picker_app = launch.app(root, port=0, block=False, out=io.StringIO())
    try:
        assert picker_app.state is None
        assert picker_app.picker.pick.value.startswith(built.state.session.session_id)
        assert picker_app.picker.open_selected()
        assert picker_app.state is not None
        assert picker_app.state.trial.state("execute") == "done"
    finally:
        picker_app.close()


def test_demo_command_prints_the_url_and_refuses_a_busy_port(tmp_path, server):
    with pytest.raises(launch.PortBusy, match="is busy"):
        launch.demo(port=server.get_port(), store=tmp_path, block=False, out=io.StringIO())
    out = io.StringIO()
    demo = launch.open_session  # a stored session opened at a rollout and frame

    sess = SessionStore(tmp_path).create(SyntheticTrial().config, "synthetic", task="stack")
    app = demo(sess.path, port=0, rollout=1, frame=2, block=False, out=out)
    try:
        assert "open http://127.0.0.1:" in out.getvalue()
        assert app.initial_rollout == 1 and app.initial_frame == 2
        assert all(app.state.trial.state(s) == "not-run" for s in STAGES)
    finally:
        app.close()
