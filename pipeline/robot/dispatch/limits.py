"""The limits of a dispatch: how it streams and how closely it is watched (`DispatchConfig`), and the
last check of the exact joint stream before anything is sent (`check_stream`).

Joints rad, positions m in the world frame (world = robot base unless `T_world_base` says otherwise).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pipeline.core.config import SERVO_PERIOD_S
from pipeline.robot.model import JOINT_NAMES, Q_MAX, Q_MIN, Nova2Model
from pipeline.robot.plan import MOVING_LINKS, PlanConfig
from pipeline.robot.timing import stream_kinematics


@dataclass(frozen=True)
class DispatchConfig:
    """Streaming and monitoring limits. `servo_period_s` is the one servo period: it overrides
    `plan.servo_period_s` (see `plan_config`)."""

    servo_period_s: float = SERVO_PERIOD_S
    max_tracking_error_rad: float = 0.08  # stop when |q_actual - q_sent| exceeds this on any joint
    feedback_timeout_s: float = 0.1  # stop when no feedback packet arrived for this long
    settle_timeout_s: float = 5.0
    plan: PlanConfig = PlanConfig()

    @property
    def plan_config(self) -> PlanConfig:
        """The PlanConfig used for planning and checks, at this config's servo period."""
        return dataclasses.replace(self.plan, servo_period_s=self.servo_period_s)


def check_stream(stream: np.ndarray, model: Nova2Model, config: PlanConfig, T_world_base: np.ndarray,
                 q_from: np.ndarray | None = None) -> str:
    """Why the joint stream (S, 6) must not be sent ("" when it may): non-finite values, joint limits,
    joint speed and acceleration between consecutive commands, workspace box and table for the TCP and link
    origins. `q_from` (6,): the joints the arm rests at before the first command (default: the first command)."""
    if not np.all(np.isfinite(stream)):
        return "the stream has non-finite joint values"
    over = np.argwhere((stream > Q_MAX + 1e-9) | (stream < Q_MIN - 1e-9))
    if len(over):
        k, j = over[0]
        return f"command {k}: {JOINT_NAMES[j]} at {stream[k, j]:.3f} rad is beyond its limit"
    if len(stream) > 1:
        ratio = np.abs(np.diff(stream, axis=0)) / (config.joint_speed_limits * config.servo_period_s)
        if ratio.max() > 1 + 1e-9:
            k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            return (f"command {k} -> {k + 1}: {JOINT_NAMES[j]} would move at {ratio[k, j]:.2f} x its speed limit "
                    f"({config.joint_speed_limits[j]:.3f} rad/s)")
        # Accelerations, from rest before the first command to rest after the last (1% over the plan's limit
        # is allowed for the join of the lead-in and the plan; the pre-flight checks the plan exactly).
        sent = stream if q_from is None else np.vstack([np.asarray(q_from, dtype=np.float64).reshape(1, 6), stream])
        qdd = np.abs(stream_kinematics(sent, config.servo_period_s).qdd)
        k_shift = 0 if q_from is None else 1
        ratio = qdd / config.joint_accel_limits
        if ratio.max() > 1.01:
            k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            return (f"command {max(int(k) - 1 - k_shift, 0)}: {JOINT_NAMES[j]} would accelerate at {qdd[k, j]:.2f} rad/s^2, "
                    f"{ratio[k, j]:.2f} x its limit ({config.joint_accel_limits[j]:.3f} rad/s^2)")
    lo, hi = np.asarray(config.workspace_min_m), np.asarray(config.workspace_max_m)
    z_min = config.table_z_m + config.table_margin_m
    for k, q in enumerate(stream):
        poses = model.link_poses(q)
        for name in MOVING_LINKS:
            p = (T_world_base @ poses[name])[:3, 3]
            if np.any(p < lo - 1e-9) or np.any(p > hi + 1e-9) or p[2] < z_min - 1e-9:
                return (f"command {k}: {name} at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m leaves the workspace box "
                        f"or goes below z = {z_min:.3f} m")
    return ""
