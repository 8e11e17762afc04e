"""Everything decided before a trial is sent to a Dobot Nova 2: `prepare` builds the program, the
time-parametrised plan and its pre-flight from a Trial (`Prepared`), and `dry_run_frames` animates
the plan for the viewer.

Frames and units: world = robot base unless `T_world_base` says otherwise; SI inside (m, rad, s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.grasp.base import backproject_pixels
from pipeline.robot.dispatch.limits import DispatchConfig
from pipeline.robot.model import Nova2Model
from pipeline.robot.plan import Plan, Preflight, Segment, build_program, plan, preflight

CLOUD_VOXEL_M = 0.005  # the pre-flight collision cloud is thinned to one point per voxel


@dataclass(frozen=True, eq=False)
class Prepared:
    """Everything decided before anything is sent.

    program: the trial's segments; plan: K samples at the servo period; preflight: its checks;
    q_start (6,) rad: the robot joints the plan starts from; summary: what will be sent, in words.
    """

    program: list[Segment]
    plan: Plan
    preflight: Preflight
    q_start: np.ndarray
    summary: list[str]


def _voxel_thin(P: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel."""
    if len(P) == 0:
        return np.zeros(0, dtype=int)
    _, idx = np.unique(np.floor(P / voxel).astype(np.int64), axis=0, return_index=True)
    return np.sort(idx)


def scene_cloud(observation, object_name: str) -> tuple[np.ndarray, np.ndarray]:
    """World points of the observation's valid depth (P, 3), thinned to CLOUD_VOXEL_M, and a (P,) mask
    of the grasped object's points (its instance mask), which the collision check exempts."""
    depth, masks = np.asarray(observation.depth), np.asarray(observation.instance_masks)
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    P = backproject_pixels(np.stack([u, v], axis=1), depth[v, u], observation.camera)
    ids = [i for i, n in observation.instance_names.items() if n == object_name]
    grasped = np.isin(masks[v, u], ids)
    keep = np.concatenate([np.flatnonzero(~grasped)[_voxel_thin(P[~grasped], CLOUD_VOXEL_M)],
                           np.flatnonzero(grasped)[_voxel_thin(P[grasped], CLOUD_VOXEL_M)]])
    return P[keep], grasped[keep]


def _trial_trajectory(trial):
    """xi*: the optimize stage's trajectory, else the retargeted one."""
    opt = trial.outputs.get("optimize")
    if opt is not None:
        return opt.trajectory
    traj = trial.outputs.get("retarget")
    if traj is None:
        raise ValueError("prepare: the trial has no trajectory: run the retarget (and optimize) stage first.")
    return traj


def prepare(trial, model: Nova2Model, q_current, config: DispatchConfig = DispatchConfig(), *,
            calibrated: bool | None = None, T_world_base=None) -> Prepared:
    """Plan and pre-flight a Trial for dispatch from the robot's joints `q_current` (6,) rad.

    Uses the grasp, xi* (optimize output, else retarget) and the observation's depth back-projected into
    the world as the collision cloud (the grasped object's instance-mask points exempt).

    Args:
        calibrated: whether the camera-to-robot transform is a real calibration. Default: the embedded
            tabletop (`trial.world is not None`) is calibrated by construction; an imported scene is
            not, because a Trial does not say whether its observation is camera-framed (the session
            manifest's `camera_framed` does, and the tool passes that in).
        T_world_base: (4, 4) robot base in the world; identity (world = robot base) by default.
    """
    grasp = trial.outputs.get("grasp")
    if grasp is None:
        raise ValueError("prepare: the trial has no grasp: run the grasp stage first.")
    traj = _trial_trajectory(trial)
    obs = trial.outputs.get("observation")
    cloud, grasped = (None, None) if obs is None else scene_cloud(obs, grasp.object_name)
    if calibrated is None:
        calibrated = trial.world is not None
    return prepare_poses(grasp.T_world_grasp, traj.T_world_ee, model, q_current, config, cloud_world=cloud,
                         grasped_mask=grasped, calibrated=calibrated, T_world_base=T_world_base)


def prepare_poses(T_world_grasp, T_world_ee, model: Nova2Model, q_current, config: DispatchConfig = DispatchConfig(),
                  *, cloud_world=None, grasped_mask=None, calibrated: bool = False, T_world_base=None) -> Prepared:
    """`prepare` from poses: grasp (4, 4) and xi* (T, 4, 4) TCP poses in the world frame."""
    q0 = np.asarray(q_current, dtype=np.float64).reshape(6).copy()
    pc = config.plan_config
    program = build_program(T_world_grasp, T_world_ee, pc)
    p = plan(program, model, q0, pc, T_world_base)
    pf = preflight(p, model, pc, q0, cloud_world, grasped_mask, calibrated=calibrated)
    return Prepared(program, p, pf, q0, _summary(p, pf, config))


def _summary(p: Plan, pf: Preflight, config: DispatchConfig) -> list[str]:
    period = config.servo_period_s
    lines = [f"ServoJ x {len(p.t)} over {p.duration_s:.2f} s at {period * 1000:.0f} ms (t={period:g})"]
    for k, v in p.gripper_events:
        seg = p.segment_names[p.segment[k]] if len(p.segment) > k else "?"
        lines.append(f"ToolDOInstant(1,{v}) at {p.t[min(k + 1, len(p.t) - 1)]:.2f} s (segment '{seg}')")
    lim = config.plan_config.joint_speed_limits
    if len(p.q) > 1:
        qd = np.abs(np.diff(p.q, axis=0)).max(axis=0) / period
        lines.append("peak joint speed " + ", ".join(f"{qd[j]:.2f}" for j in range(6)) +
                     f" rad/s (limit {lim[0]:.2f})")
    lines.append("start at joints (deg) " + ", ".join(f"{np.rad2deg(v):.1f}" for v in p.q[0]))
    lines.append("EnableRobot() first if the arm is disabled; Stop() on any deviation or error")
    lines.append("pre-flight OK" if pf.ok else
                 "pre-flight REFUSES: " + "; ".join(f"{c.name}: {c.detail}" for c in pf.failures))
    return lines


def dry_run_frames(prepared: Prepared, model: Nova2Model,
                   fps: float = 30.0) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """Frames for animating the plan: times (F,) at `fps` from 0 to the plan's end (the last frame is the
    last sample) and, per frame, T_world_link (4, 4) of base_link, Link1..Link6 and "tcp" (joints
    interpolated linearly between samples)."""
    if fps <= 0:
        raise ValueError(f"dry_run_frames: fps should be > 0, got {fps}.")
    p = prepared.plan
    n = int(np.floor(p.duration_s * fps + 1e-9)) + 1
    t = np.arange(n) / fps
    if t[-1] < p.duration_s - 1e-9:  # end on the last sample
        t = np.append(t, p.duration_s)
    T_wb = p.T_world_base
    frames = []
    for ti in t:
        q = np.array([np.interp(ti, p.t, p.q[:, j]) for j in range(6)])
        frames.append({name: T_wb @ T for name, T in model.link_poses(q).items()})
    return t, frames
