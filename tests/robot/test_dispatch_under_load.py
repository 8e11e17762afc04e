"""The app's dispatch under load, with the default limits (DispatchConfig(): 100 ms feedback watchdog,
0.08 rad deviation): the app serves 4 browsers (websocket clients of its real viser server), one spinning
process per core keeps every core busy, and the simulated controller runs in a process of its own (it
stands in for the arm, another machine). The stream runs in the app's dedicated dispatch process.

- a stream ends without a spurious stop (a few seconds by default; 20 s under `-m slow`);
- the Robot tab's Stop, pressed from another browser, stops it, and the Stop() reaches the controller
  within 100 ms of the app's stop call;
- a cut link (the controller killed mid-stream) stops it (last: it ends the module's controller).
The app, its browsers and the load are built once for the module (under load that takes about 20 s).
Latencies are printed by `emboalign-viz bench dispatch`; here only the behaviour is checked.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import pytest
import viser

from emboalign_viz.app.server import serve
from emboalign_viz.app.state import AppState
from emboalign_viz.bench.dispatch_load import SimProcess, WsBrowsers, busy_load, pregrasp_q, sweep_prepared
from emboalign_viz.store.sessions import SessionStore
from pipeline.robot.dispatch import DispatchConfig
from pipeline.robot.model import Nova2Model
from tests.app.synthetic_trial import SyntheticTrial, wait_for

from .helpers import free_host

BROWSERS = 4
DEFAULT = DispatchConfig()


@dataclass
class Loaded:
    sim: SimProcess
    app: object
    browsers: list  # one WsBrowsers of one connection per browser, in the order of `ids`
    ids: list  # the app's client id of each browser


@pytest.fixture(scope="module")
def model() -> Nova2Model:
    return Nova2Model()


@pytest.fixture(scope="module")
def q0(model):
    return pregrasp_q(model, DEFAULT)


@pytest.fixture(scope="module")
def loaded(tmp_path_factory, q0):
    host = free_host()
    tmp_path = tmp_path_factory.mktemp("under-load")
    with SimProcess(host, q0) as sim, busy_load(os.cpu_count() or 2):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        trial = SyntheticTrial()
        session = SessionStore(tmp_path / "store").create(trial.config, "synthetic", task=trial.config.task)
        state = AppState(trial, session)
        app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
        browsers, ids = [], []
        try:
            for i in range(BROWSERS):  # one at a time, so that each connection's client id is known
                browsers.append(WsBrowsers(server.get_port(), 1))
                assert wait_for(lambda: len(app.views) == i + 1, 60), "the app did not build the browser's tabs"
                ids.append(next(cid for cid in app.views if cid not in ids))
            assert app.robot.config is None  # the defaults: DispatchConfig()
            ok, msg = app.robot.connect(ids[0], host, kind="simulated controller")
            assert ok, msg
            yield Loaded(sim, app, browsers, ids)
        finally:
            for b in browsers:
                b.close()
            app._stop.set()
            app.robot.close()
            state.close()
            server.stop()
    assert app.robot.process is None


def _dispatch(loaded: Loaded, model, q0, seconds: float):
    loaded.sim.set_joints(q0)  # where the previous test left the arm does not matter
    assert wait_for(lambda: abs(loaded.app.robot.current_q() - q0).max() < 1e-6, 5)
    prepared = sweep_prepared(model, q0, seconds, DEFAULT)
    loaded.app.robot.prepared = prepared  # what Pre-flight leaves (the session's trial here is synthetic)
    ok, msg = loaded.app.robot.dispatch(loaded.ids[0])
    assert ok, msg
    return prepared


def _stream_without_a_spurious_stop(loaded: Loaded, model, q0, seconds: float) -> None:
    prepared = _dispatch(loaded, model, q0, seconds)
    assert prepared.plan.duration_s >= seconds
    link = loaded.app.robot
    assert wait_for(lambda: not link.dispatching, prepared.plan.duration_s + 30)
    record = link.last_record
    assert record is not None and record.outcome == "completed", (record and record.reason, link.last_error)
    assert len(record.t_sent) >= len(prepared.plan.t)
    assert all(b.received[0] > 10 for b in loaded.browsers)  # every browser was being served meanwhile


def test_a_short_stream_under_load_ends_without_a_spurious_stop(loaded, model, q0):
    _stream_without_a_spurious_stop(loaded, model, q0, 4.0)


@pytest.mark.slow
def test_a_20_s_stream_under_load_ends_without_a_spurious_stop(loaded, model, q0):
    _stream_without_a_spurious_stop(loaded, model, q0, 20.0)


def test_stop_from_another_browser_under_load(loaded, model, q0):
    link = loaded.app.robot
    calls = []
    stop = link.stop

    def timed_stop():
        calls.append(time.monotonic())
        return stop()

    link.stop = timed_stop  # the Robot tab's Stop calls link.stop(): note when, in the app's process
    try:
        prepared = _dispatch(loaded, model, q0, 6.0)
        assert wait_for(lambda: "ServoJ" in link.status().progress, 10)
        time.sleep(0.5)
        view = loaded.app.views[loaded.ids[2]]  # a browser that does not hold the robot
        assert view.robot.stop_button.visible
        t_click = loaded.browsers[2].click(0, view.robot.stop_button._impl.uuid)
        assert wait_for(lambda: not link.dispatching, 5)
    finally:
        del link.stop
    record = link.last_record
    assert record.outcome == "stopped" and record.reason == "stopped by the operator", record.reason
    assert len(record.t_sent) < len(prepared.plan.t)
    received = [t for t, text in loaded.sim.stops() if text == "Stop()" and t >= t_click]
    assert calls and received, (calls, loaded.sim.stops())
    assert received[0] - calls[0] < 0.1, f"Stop() reached the controller {1000 * (received[0] - calls[0]):.1f} ms " \
                                         "after the app's stop call"
    assert not loaded.sim.snapshot()["moving"]


def test_a_cut_link_under_load_stops_the_stream(loaded, model, q0):
    link = loaded.app.robot
    prepared = _dispatch(loaded, model, q0, 6.0)
    assert wait_for(lambda: "ServoJ" in link.status().progress, 10)
    time.sleep(0.5)
    t_cut = time.monotonic()
    loaded.sim.kill()
    assert wait_for(lambda: not link.dispatching, 5)
    record = link.last_record
    assert record.outcome == "lost-connection", record.reason
    assert len(record.t_sent) < len(prepared.plan.t)
    assert "dashboard" in record.reason or "feedback" in record.reason, record.reason
    assert time.monotonic() - t_cut < 5
    assert link.process.alive  # the link reports the loss; the holder disconnects
