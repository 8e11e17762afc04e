"""`emboalign-viz bench dispatch`: the ServoJ stream's timing under load, in-process against its own process.

The load (the same as tests/robot/test_dispatch_under_load.py): the app (a real viser server and the
app's panels) serving `browsers` websocket clients, and `load` spinning processes. The simulated
controller runs in a process of its own (it stands in for the arm, another machine). In the same run,
two ways of streaming are measured:

- "in-process": a `Dispatcher` on a thread of the app's process with its own `DobotClient` (before
  issue 13); a stop is `Dispatcher.stop()` called from the app's thread;
- "dedicated process": a `RobotLink` of the app's process, whose `DispatchProcess` streams (SCHED_FIFO
  where permitted) and whose live arm every browser is shown (`LiveRobot`); a stop is `RobotLink.stop()`
  (what the Robot tab's Stop calls). It is not the app's own link only because the app here has no
  optimized trial to store a record in (tests/robot/test_dispatch_under_load.py drives the app's own).

Per mode: one stream of `seconds` with the default limits (100 ms feedback watchdog, 0.08 rad
deviation): its outcome (any stop is spurious), the gaps between the feedback packets the watchdog
saw (p50 / p95 / max; the controller sends one every 8 ms), the watchdog margin (100 ms minus the
largest gap) and the ServoJ send jitter (|interval - 30 ms|, p95 / max); then `stops` streams stopped
after a random 0.3-0.8 s, with the stop latency from the stop call (app process) to the controller
receiving Stop() (p50 / p95 / max). Ratios are dedicated / in-process. Nothing is asserted.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from emboalign_viz.bench.dispatch_load import SimProcess, WsBrowsers, busy_load, pregrasp_q, sweep_prepared
from pipeline.core.config import PipelineConfig
from pipeline.robot.client import DobotClient
from pipeline.robot.dispatch import DispatchConfig, Dispatcher
from pipeline.robot.model import Nova2Model

MODES = ("in-process", "dedicated process")
STOP_PLAN_S = 2.5  # the streams that get stopped last about this long


def start_sim(q0_rad, first: int = 2, last: int = 249) -> SimProcess:
    """A SimProcess on the first free 127.0.2.k (127.0.0.x is the tests', 127.0.1.x the app's)."""
    error: Exception | None = None
    for k in range(first, last + 1):
        try:
            return SimProcess(f"127.0.2.{k}", q0_rad)
        except OSError as e:
            error = e
    raise OSError(f"no free loopback address 127.0.2.{first}..{last} ({error})")


def stream_stats(record, watchdog_s: float) -> dict:
    """Feedback gaps seen by the watchdog and ServoJ send jitter of one record (ms)."""
    gaps = np.diff(record.t_feedback) * 1000 if len(record.t_feedback) > 1 else np.zeros(1)
    jitter = np.abs(np.diff(record.t_sent) * 1000 - 30.0) if len(record.t_sent) > 1 else np.zeros(1)
    return {"outcome": record.outcome, "reason": record.reason, "n_sent": int(len(record.t_sent)),
            "feedback_gap_ms": _pcts(gaps), "watchdog_margin_ms": float(watchdog_s * 1000 - gaps.max()),
            "servoj_jitter_ms": {"p95": float(np.percentile(jitter, 95)), "max": float(jitter.max())},
            "max_tracking_error_rad": record.max_tracking_error_rad}


def _pcts(x) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if not len(x):
        return {"p50": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    return {"p50": float(np.percentile(x, 50)), "p95": float(np.percentile(x, 95)), "max": float(x.max()),
            "n": int(len(x))}


class _InProcess:
    """The baseline: a Dispatcher on a thread of this (the app's) process."""

    def __init__(self, host: str, model, config) -> None:
        self.client = DobotClient(host).connect()
        self.dispatcher = Dispatcher(self.client, model, config)
        self._box: dict = {}
        self._thread: threading.Thread | None = None

    def start(self, prepared) -> None:
        self._box = {}
        self._thread = threading.Thread(target=lambda: self._box.update(r=self.dispatcher.run(prepared, armed=True)),
                                        daemon=True, name="bench-in-process-dispatch")
        self._thread.start()

    def stop(self) -> None:
        self.dispatcher.stop()

    def wait(self, timeout_s: float):
        self._thread.join(timeout_s)
        return self._box.get("r")

    def close(self) -> None:
        self.client.close()


class _Dedicated:
    """The app's RobotLink (its DispatchProcess streams), held by browser `holder`."""

    def __init__(self, server, model, host: str, holder: int) -> None:
        from emboalign_viz.app.panels.dispatch import LiveRobot  # heavy: the app's scene, only for this benchmark
        from emboalign_viz.app.robot_link import RobotLink  # heavy: as above

        self.link, self.holder = RobotLink(lambda: None, model=model), holder
        self.live = LiveRobot(server, self.link)
        ok, msg = self.link.connect(holder, host, kind="simulated controller")
        if not ok:
            raise RuntimeError(msg)

    def start(self, prepared) -> None:
        self.link.prepared = prepared
        ok, msg = self.link.dispatch(self.holder)
        if not ok:
            raise RuntimeError(msg)

    def stop(self) -> None:
        self.link.stop()

    def wait(self, timeout_s: float):
        end = time.monotonic() + timeout_s
        while self.link.dispatching and time.monotonic() < end:
            time.sleep(0.01)
        return None if self.link.dispatching else self.link.last_record

    def close(self) -> None:
        self.link.close()
        self.live.remove()


def _measure(runner, sim: SimProcess, q0, long_plan, short_plan, stops: int, config, rng, say) -> dict:
    sim.set_joints(q0)
    time.sleep(0.1)
    runner.start(long_plan)
    rec = runner.wait(long_plan.plan.duration_s + 30)
    out = {"stream": stream_stats(rec, config.feedback_timeout_s) if rec is not None else {"outcome": "none"}}
    say(f"    stream {long_plan.plan.duration_s:.1f} s: {out['stream']['outcome']}")
    latencies, outcomes = [], []
    for _ in range(stops):
        sim.set_joints(q0)
        time.sleep(0.1)
        runner.start(short_plan)
        time.sleep(rng.uniform(0.3, 0.8))
        t_call = time.monotonic()
        runner.stop()
        rec = runner.wait(10)
        outcomes.append("none" if rec is None else rec.outcome)
        got = [t for t, text in sim.stops() if t >= t_call and text == "Stop()"]
        latencies.append((min(got) - t_call) * 1000 if got else float("nan"))
    out["stop_latency_ms"] = _pcts([v for v in latencies if v == v])
    out["stop_outcomes"] = outcomes
    say(f"    {stops} stops: p95 {out['stop_latency_ms']['p95']:.1f} ms")
    return out


def bench_dispatch(*, seconds: float = 10.0, stops: int = 8, load: int | None = None, browsers: int = 4,
                   seed: int = 0, quiet: bool = False) -> dict:
    """Measure both modes under the same load (see the module docstring); returns every figure."""
    import viser  # heavy: the app's viewer, only for this benchmark

    from emboalign_viz.app.server import serve  # heavy: the whole app, only for this benchmark
    from emboalign_viz.app.state import AppState  # heavy: as above
    from pipeline.graph.trial import Trial  # heavy: the stage graph, only to give the app a session
    from pipeline.sim import make_world  # heavy: the tabletop, as above

    def say(text: str) -> None:
        if not quiet:
            print(text, flush=True)

    load = (os.cpu_count() or 2) if load is None else load
    config = DispatchConfig()
    model = Nova2Model()
    q0 = pregrasp_q(model, config)
    long_plan = sweep_prepared(model, q0, seconds, config)
    short_plan = sweep_prepared(model, q0, STOP_PLAN_S, config)
    rng = np.random.default_rng(seed)
    cfg = PipelineConfig(n_rollouts=6, n_frames=24, seed=9)
    result: dict = {"load_processes": load, "browsers": browsers, "stream_s": long_plan.plan.duration_s,
                    "stops": stops, "watchdog_ms": config.feedback_timeout_s * 1000,
                    "max_tracking_error_rad": config.max_tracking_error_rad, "modes": {}}
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    trial = Trial(cfg, world=make_world(cfg.task, cfg.seed, cfg.width, cfg.height))
    app = serve(AppState(trial, None), server)
    ws = None
    try:
        with start_sim(q0) as sim, busy_load(load):
            result["controller_priority"] = sim.priority
            ws = WsBrowsers(server.get_port(), browsers)
            end = time.monotonic() + 60
            while len(app.views) < browsers and time.monotonic() < end:
                time.sleep(0.05)
            holder = sorted(app.views)[0]
            for mode in MODES:
                say(f"  {mode}:")
                runner = (_InProcess(sim.host, model, config) if mode == MODES[0]
                          else _Dedicated(server, model, sim.host, holder))
                try:
                    if mode == MODES[1]:
                        result["priority"] = runner.link.priority
                    result["modes"][mode] = _measure(runner, sim, q0, long_plan, short_plan, stops, config, rng, say)
                finally:
                    runner.close()
    finally:
        if ws is not None:
            ws.close()
        app.close()
    a, b = (result["modes"][m] for m in MODES)
    result["ratio_dedicated_over_in_process"] = {
        "stop_latency_p95": _ratio(b["stop_latency_ms"]["p95"], a["stop_latency_ms"]["p95"]),
        "stop_latency_max": _ratio(b["stop_latency_ms"]["max"], a["stop_latency_ms"]["max"]),
        "feedback_gap_max": _ratio(b["stream"].get("feedback_gap_ms", {}).get("max"),
                                   a["stream"].get("feedback_gap_ms", {}).get("max"))}
    return result


def _ratio(x, y) -> float:
    return float("nan") if x is None or y is None or not y else float(x) / float(y)


def format_bench_dispatch(r: dict) -> str:
    """The result as a table."""
    lines = [f"dispatch under load: {r['load_processes']} spinning processes, the app serving {r['browsers']} "
             f"websocket browsers; default limits (watchdog {r['watchdog_ms']:.0f} ms, deviation "
             f"{r['max_tracking_error_rad']} rad); controller in its own process ({r.get('controller_priority', '?')})",
             f"dedicated process priority: {r.get('priority', '?')}",
             f"{'mode':<18} {'stream':<16} {'fb gap p50/p95/max ms':>22} {'margin ms':>10} "
             f"{'servoj jit p95/max':>19} {'stop p50/p95/max ms':>21}"]
    for mode, m in r["modes"].items():
        s, g, lat = m["stream"], m["stream"].get("feedback_gap_ms", {}), m["stop_latency_ms"]
        j = s.get("servoj_jitter_ms", {})
        lines.append(f"{mode:<18} {s['outcome'][:16]:<16} "
                     f"{g.get('p50', float('nan')):6.1f}/{g.get('p95', float('nan')):5.1f}/{g.get('max', float('nan')):6.1f}"
                     f"  {s.get('watchdog_margin_ms', float('nan')):9.1f} "
                     f"{j.get('p95', float('nan')):8.1f}/{j.get('max', float('nan')):6.1f}     "
                     f"{lat['p50']:5.1f}/{lat['p95']:5.1f}/{lat['max']:6.1f}")
        if s["outcome"] != "completed":
            lines.append(f"{'':<18} spurious stop: {s.get('reason', '')}")
        lines.append(f"{'':<18} stopped runs: {', '.join(sorted(set(m['stop_outcomes'])))} (n={len(m['stop_outcomes'])})")
    q = r["ratio_dedicated_over_in_process"]
    lines.append(f"ratio dedicated / in-process: stop p95 {q['stop_latency_p95']:.2f}, stop max "
                 f"{q['stop_latency_max']:.2f}, feedback gap max {q['feedback_gap_max']:.2f}")
    return "\n".join(lines)
