"""The execute stage of an imported scene: the trial planned and pre-flighted on the Nova 2 model, and
with a simulated controller also streamed to it.

A real scene has no simulator to judge the task, so the execute stage says what can be said without one:

- **plan-only** (the default): the whole program (approach, descend, close, follow xi*, open, retreat)
  is planned from the arm's home joints and checked by every pre-flight check of `pipeline.robot.plan`
  (reach, limits, speeds, table, collision with the observation's cloud, calibration). Nothing moves.
- **simulated-controller** (`trial.robot_sim` set): when the pre-flight passes, the plan is also streamed
  with ServoJ to a simulated Dobot controller on loopback (`pipeline.robot.simulator`, the real protocol
  over TCP), under the same watch as a dispatch, and judged by the same rule as a dispatch
  (`execution_from_dispatch`): a scene without a tabletop is not judged.

Neither judges the task: the verdict's `details["judged"]` is False and its reason says what a person
should annotate. `details["plan_ok"]` says whether the plan passed, and `details["preflight"]` lists every
check with its sentence.

Frames and units: world = robot base (the scene's T_world_cam is the camera-to-base calibration); SI.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Execution, Trajectory, Verdict
from pipeline.execute.controller import execution_from_dispatch
from pipeline.robot.dispatch import DispatchConfig, Dispatcher, prepare
from pipeline.robot.model import Nova2Model
from pipeline.robot.simulator import HOME_Q_RAD

PLAN_ONLY = "plan-only"
SIMULATED = "simulated-controller"


def preflight_details(prepared) -> list[dict[str, Any]]:
    """Every pre-flight check as {name, ok, detail, waypoint}, in the order they ran."""
    return [{"name": c.name, "ok": bool(c.ok), "detail": c.detail, "waypoint": c.waypoint}
            for c in prepared.preflight.checks]


def plan_verdict(prepared, source: str = PLAN_ONLY) -> Verdict:
    """The verdict of a plan that was not executed: not judged; the reason names every refusal."""
    checks = preflight_details(prepared)
    ok = prepared.preflight.ok
    if ok:
        reason = (f"plan-only: the Nova 2 plan passes all {len(checks)} pre-flight checks "
                  f"({prepared.plan.duration_s:.1f} s of ServoJ); not executed, so the task is not judged: "
                  "annotate the outcome after running it on the arm")
    else:
        fails = "; ".join(f"{c['name']}: {c['detail']}" for c in checks if not c["ok"])
        reason = f"plan-only: the pre-flight refuses the plan ({fails})"
    return Verdict(False, source, {"judged": False, "plan_ok": bool(ok), "preflight": checks,
                                   "plan_duration_s": float(prepared.plan.duration_s)}, reason)


def _plan_record(prepared) -> dict[str, Any]:
    p = prepared.plan
    return {"plan_t": np.asarray(p.t), "plan_q": np.asarray(p.q), "q_start": np.asarray(prepared.q_start),
            "summary": list(prepared.summary)}


def execute_imported(trial, trajectory: Trajectory, ctx: StageContext | None = None,
                     model: Nova2Model | None = None, config: DispatchConfig | None = None) -> Execution:
    """Plan and pre-flight `trajectory` with the trial's grasp; on a simulated controller too when asked.

    Args:
        trial: the trial (its grasp, observation cloud, `camera_framed` flag and `robot_sim` choice are read).
        trajectory: xi*, TCP poses in the world (= robot base) frame.
        model, config: the arm model and the dispatch limits (defaults: `Nova2Model()`, `DispatchConfig()`).
    """
    ctx = ctx or StageContext()
    model = model or Nova2Model()
    robot_sim = getattr(trial, "robot_sim", None)
    config = config or (robot_sim if isinstance(robot_sim, DispatchConfig) else DispatchConfig())
    ctx.progress(0.05, "execute: planning on the Nova 2 model")
    prepared = prepare(trial, model, HOME_Q_RAD, config, calibrated=not bool(getattr(trial, "camera_framed", False)))
    record = _plan_record(prepared)
    if not robot_sim or not prepared.preflight.ok:
        verdict = plan_verdict(prepared)
        ctx.progress(1.0, "execute: " + ("plan OK" if verdict.details["plan_ok"] else "plan refused"))
        return Execution(verdict=verdict, trajectory_source=trajectory.source, record=record)
    ctx.progress(0.1, "execute: streaming to the simulated controller")
    dispatch_record = run_on_simulator(prepared, model, config, ctx)
    ex = execution_from_dispatch(trial, dispatch_record, SIMULATED, None, model=model)
    details = {**ex.verdict.details, "plan_ok": True, "preflight": preflight_details(prepared),
               "plan_duration_s": float(prepared.plan.duration_s)}
    return Execution(verdict=Verdict(False, SIMULATED, details, ex.verdict.reason),
                     trajectory_source=ex.trajectory_source, record={**ex.record, **record})


def run_on_simulator(prepared, model: Nova2Model, config: DispatchConfig, ctx: StageContext):
    """Stream a prepared plan to a simulated controller started for it on a free loopback address."""
    from pipeline.robot.client import DobotClient  # heavy: only when a simulated controller is asked for
    from pipeline.robot.simulator import start_on_free_loopback  # heavy: its servers, only when asked for

    sim = start_on_free_loopback(q0_rad=prepared.q_start)
    try:
        with DobotClient(sim.host, sim.dashboard_port, sim.feedback_port) as client:
            return Dispatcher(client, model, config).run(
                prepared, armed=True, on_progress=lambda f, msg: ctx.progress(0.1 + 0.9 * f, f"execute: {msg}"),
                cancel=ctx.cancel_event)
    finally:
        sim.stop()
