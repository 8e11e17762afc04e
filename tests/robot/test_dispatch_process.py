"""The dispatch in its own process (`DispatchProcess`) against the simulated controller, with the default
limits (100 ms feedback watchdog, 0.08 rad deviation): a full stream, a refusal, Stop and its latency,
an emergency stop and recovery, a cut link, no orphan when the app dies, and the priority report."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from pipeline.robot.client import DobotConnectionError
from pipeline.robot.dispatch import DispatchConfig, DispatchProcess
from pipeline.robot.dispatch.channel import raise_priority
from pipeline.robot.model import Nova2Model
from pipeline.robot.simulator import HOME_Q_RAD, SimController

from .helpers import free_host
from .test_dispatch import FAST, servoj_sent, small_prepared

DEFAULT = DispatchConfig()


@pytest.fixture(scope="module")
def model() -> Nova2Model:
    return Nova2Model()


@pytest.fixture
def stops():
    """(time.monotonic(), text) of every Stop() / EmergencyStop(1) the controller receives."""
    return []


@pytest.fixture
def sim(host, stops):
    def on_request(text, reply):
        if text in ("Stop()", "EmergencyStop(1)"):
            stops.append((time.monotonic(), text))

    with SimController(host, on_request=on_request) as s:
        yield s


@pytest.fixture
def proc(sim, model):
    with DispatchProcess(sim.host, model=model, config=FAST) as p:
        yield p
    assert not p.alive


def _wait_sent(sim, n, timeout=5.0):
    deadline = time.monotonic() + timeout
    while len(servoj_sent(sim)) < n:
        assert time.monotonic() < deadline, "the dispatch did not start streaming"
        time.sleep(0.005)


def test_a_full_stream_from_the_process_with_the_default_limits(sim, proc, model):
    assert FAST.feedback_timeout_s == DEFAULT.feedback_timeout_s == 0.1
    assert FAST.max_tracking_error_rad == DEFAULT.max_tracking_error_rad == 0.08
    assert proc.priority and proc.pid != os.getpid()
    fb = proc.latest_feedback(1.0)
    np.testing.assert_allclose(fb.q_actual_rad, HOME_Q_RAD, atol=1e-6)
    prepared = small_prepared(model, fb.q_actual_rad)
    seen = []
    proc.run(prepared, armed=True, on_progress=lambda f, text: seen.append(f))
    with pytest.raises(RuntimeError, match="already running"):
        proc.run(prepared, armed=True)
    record = proc.wait(30)
    assert record is not None and record.outcome == "completed", proc.state()
    assert seen[-1] == 1.0 and proc.state().outcome == "completed" and not proc.running
    np.testing.assert_allclose(np.stack(servoj_sent(sim)), record.q_sent, atol=1e-5)
    assert [v for _, v in record.gripper_events] == [1, 0]
    np.testing.assert_allclose(sim.state_snapshot().q_rad, prepared.plan.q[-1], atol=1e-4)
    assert proc.robot_mode() == 5 and proc.alarms() == ()
    with pytest.raises(ValueError, match="not a call"):
        proc.call("send_raw", "PowerOn()")


def test_a_refusal_sends_nothing(sim, proc, model):
    record = (proc.run(small_prepared(model, HOME_Q_RAD), armed=False), proc.wait(10))[1]
    assert record.outcome == "refused" and "not armed" in record.reason
    assert servoj_sent(sim) == []


def test_stop_reaches_the_controller_within_100_ms_and_nothing_follows_it(sim, proc, model, stops):
    prepared = small_prepared(model, HOME_Q_RAD)
    proc.run(prepared, armed=True)
    _wait_sent(sim, 10)
    t_call = time.monotonic()
    assert proc.stop()
    record = proc.wait(5)
    assert record.outcome == "stopped" and record.reason == "stopped by the operator"
    latency = stops[0][0] - t_call
    assert stops[0][1] == "Stop()" and 0 <= latency < 0.1, latency
    texts = [txt for _, txt in sim.received()]
    assert not any(txt.startswith("ServoJ") for txt in texts[texts.index("Stop()"):])
    assert not sim.state_snapshot().moving and len(record.t_sent) < len(prepared.plan.t)


def test_emergency_stop_then_recovery_and_a_second_dispatch(sim, proc, model):
    proc.run(small_prepared(model, HOME_Q_RAD), armed=True)
    _wait_sent(sim, 10)
    proc.emergency_stop()
    record = proc.wait(5)
    assert record.outcome == "stopped" and "emergency stop" in record.reason
    snap = sim.state_snapshot()
    assert snap.estop and snap.robot_mode == 9 and not snap.moving
    proc.call("emergency_stop", False)
    proc.clear_error()
    proc.enable()
    time.sleep(0.1)
    again = small_prepared(model, proc.latest_feedback(0.5).q_actual_rad)
    proc.run(again, armed=True)
    assert proc.wait(30).outcome == "completed"


@pytest.mark.parametrize("cut", ["controller-stopped", "sockets-closed"])
def test_a_cut_link_ends_the_stream_as_lost_connection(sim, proc, model, cut):
    proc.run(small_prepared(model, HOME_Q_RAD), armed=True)
    _wait_sent(sim, 10)
    t_cut = time.monotonic()
    if cut == "controller-stopped":
        sim.stop()
    else:
        with sim._lock:
            conns = list(sim._dash_conns + sim._fb_conns)
        for c in conns:
            c.shutdown(socket.SHUT_RDWR)
    record = proc.wait(5)
    assert record is not None and record.outcome == "lost-connection", record
    assert time.monotonic() - t_cut < 1.0
    assert proc.alive  # the process reports; the app decides to disconnect


def test_connecting_to_nothing_raises_and_leaves_no_process():
    with pytest.raises(DobotConnectionError, match="could not connect"):
        DispatchProcess(free_host(), timeout_s=0.5).start()
    assert not [p for p in __import__("multiprocessing").active_children() if p.name.startswith("emboalign-dispatch")]


APP_THAT_DIES = textwrap.dedent("""
    import sys, time
    from pipeline.robot.dispatch import DispatchProcess
    from pipeline.robot.model import Nova2Model
    from pipeline.robot.simulator import HOME_Q_RAD
    from tests.robot.test_dispatch import small_prepared
    if __name__ == "__main__":
        model = Nova2Model()
        p = DispatchProcess(sys.argv[1], model=model).start()
        p.run(small_prepared(model, HOME_Q_RAD), armed=True)
        print(p.pid, flush=True)
        time.sleep(60)
""")


def test_a_killed_app_leaves_no_stream_and_no_process(sim, tmp_path, stops):
    script = tmp_path / "app.py"
    script.write_text(APP_THAT_DIES)
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    app = subprocess.Popen([sys.executable, str(script), sim.host], stdout=subprocess.PIPE, text=True, env=env)
    try:
        pid = int(app.stdout.readline())
        _wait_sent(sim, 10, timeout=20)
        app.send_signal(signal.SIGKILL)
        app.wait(5)
        deadline = time.monotonic() + 10
        while _exists(pid):
            assert time.monotonic() < deadline, "the dispatch process outlived its app"
            time.sleep(0.05)
    finally:
        if app.poll() is None:
            app.kill()
    assert [t for t, _ in stops]  # it stopped the arm on its way out
    time.sleep(0.1)
    assert not sim.state_snapshot().moving


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (not yet reaped by the dead app's init) has exited
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_priority_is_reported_and_never_an_error():
    assert raise_priority(False) == "normal (not requested)"
    box = {}
    th = threading.Thread(target=lambda: box.update(p=raise_priority(True)))  # a thread: the test process keeps its own
    th.start()
    th.join()
    assert box["p"].startswith(("SCHED_FIFO", "nice", "normal"))
