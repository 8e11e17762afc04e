"""The judge of a trajectory executed by a Dobot Nova 2 controller (simulated or real): the joint
stream it actually executed, recorded by `pipeline.robot.dispatch.Dispatcher`, becomes the pipeline's
`Execution`, judged by the embedded tabletop's success check when there is a tabletop.

Frames and units: world = robot base; SI (m, rad, s).
"""

from __future__ import annotations

import numpy as np

from pipeline.core.config import SERVO_PERIOD_S
from pipeline.core.types import Execution, Verdict
from pipeline.robot.dispatch import DispatchRecord
from pipeline.robot.model import Nova2Model
from pipeline.sim import execute


def _held_interval(record: DispatchRecord) -> tuple[float | None, float | None]:
    """(t_close, t_open) of the executed gripper events: the first close, the first open after it (None
    when it never happened)."""
    t_close = next((t for t, v in record.gripper_events if v == 1), None)
    if t_close is None:
        return None, None
    return t_close, next((t for t, v in record.gripper_events if v == 0 and t >= t_close), None)


def _executed_tcp(record: DispatchRecord, model: Nova2Model, t0: float, t1: float,
                  period: float) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,), TCP poses (N, 4, 4)) of the executed joint stream (feedback), resampled at `period` over
    [t0, t1]."""
    t = np.arange(t0, t1, period)
    t = np.append(t, t1) if len(t) == 0 or t1 - t[-1] > 1e-6 else t
    q = np.stack([np.interp(t, record.t_feedback, record.q_feedback[:, j]) for j in range(6)], axis=1)
    return t, model.fk_batch(q)


def execution_from_dispatch(trial, record: DispatchRecord, source: str, world=None, *,
                            model: Nova2Model | None = None, period_s: float = SERVO_PERIOD_S) -> Execution:
    """The Execution of a dispatch, judged on the embedded tabletop when `world` is given.

    With a world (closing the loop in simulation), the executed joint stream (q_feedback) becomes TCP
    poses with `model.fk`, resampled at `period_s` (the ServoJ period), and only the part between the
    executed ToolDO close and open events is judged with `pipeline.sim.execute`, with the feedback times
    as the poses' own timing: the object is held exactly while the gripper was closed, the close pose the
    arm actually reached is the grasp, and the same contact check as the kinematic executor's runs at every
    sample (a gripper or the carried object more than `pipeline.sim.MAX_PENETRATION_M` inside another body
    fails, at the dispatch's time). Approach and retreat are not judged (as for the kinematic executor,
    which also starts at the grasp). A dispatch that did not complete is never a success, whatever the
    world check says (its details are kept).

    Without a world there is no success check: the verdict says success=False with details
    {"judged": False} and a reason asking for a human annotation; callers should not store it as a
    verdict (the `dispatch` command does not).

    Args:
        source: "simulated-controller" or "real-robot".
        model: the arm model of the dispatch (default `Nova2Model()`, the tabletop gripper's TCP).
    """
    if source not in ("simulated-controller", "real-robot"):
        raise ValueError(f"source: expected 'simulated-controller' or 'real-robot', got {source!r}")
    model = model or Nova2Model()
    traj = trial.outputs.get("optimize")
    traj = traj.trajectory if traj is not None else trial.outputs.get("retarget")
    rec = record.to_record()
    rec["planned_T_world_tcp"] = model.fk_batch(record.planned_q)
    if traj is not None:
        rec["xi_T_world_ee"] = traj.T_world_ee
    t_close, t_open = _held_interval(record)
    dispatch = {"outcome": record.outcome, "reason": record.reason, "t_close": t_close, "t_open": t_open,
                "max_tracking_error_rad": record.max_tracking_error_rad, "judged": world is not None}
    source_name = traj.source if traj is not None else ""
    if world is None:
        verdict = Verdict(False, source, {"dispatch": dispatch, "judged": False},
                          f"not judged: no success check without the embedded tabletop; annotate the outcome "
                          f"(dispatch {record.outcome}: {record.reason})")
        return Execution(verdict=verdict, trajectory_source=source_name, record=rec)
    grasp = trial.outputs["grasp"]
    if t_close is None or len(record.t_feedback) == 0:
        verdict = Verdict(False, source, {"dispatch": dispatch, "judged": True},
                          f"failed: the gripper never closed (dispatch {record.outcome}: {record.reason})")
        return Execution(verdict=verdict, trajectory_source=source_name, record=rec)
    t_end = min(t_open if t_open is not None else record.t_feedback[-1], float(record.t_feedback[-1]))
    t_held, T_held = _executed_tcp(record, model, t_close, max(t_end, t_close), period_s)
    verdict, sim_record = execute(world, T_held, T_held[0], grasp.object_name, t_s=t_held, servo_period_s=period_s)
    dispatch["grasp_offset_m"] = float(np.linalg.norm(T_held[0][:3, 3] - grasp.T_world_grasp[:3, 3]))
    details = {**verdict.details, "dispatch": dispatch, "judged": True}
    success = bool(verdict.success and record.outcome == "completed")
    reason = verdict.reason if record.outcome == "completed" else (
        f"failed: dispatch {record.outcome} ({record.reason}); world check: {verdict.reason}")
    rec["tabletop"] = sim_record
    rec["held_T_world_tcp"] = T_held
    return Execution(verdict=Verdict(success, source, details, reason), trajectory_source=source_name, record=rec)
