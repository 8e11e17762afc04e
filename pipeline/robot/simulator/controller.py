"""The simulated controller's state machine: power, enable, alarms, e-stop and pause, the motion queue
with its queue ids, the joints and the I/O, and the feedback packet they make.

`ControllerState` knows nothing of sockets or threads; the server (`server.py`) calls it under its lock.
Joints rad, times s; the wire's units (degrees, mm) appear only in `feedback`.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass

import numpy as np

from pipeline.robot.codes import ALARM_IK_OUT_OF_RANGE, RobotMode, joint_limit_alarm, overspeed_alarm
from pipeline.robot.feedback import Feedback
from pipeline.robot.frames import T_to_dobot_pose
from pipeline.robot.model import Q_MAX, Q_MIN, QD_MAX, TCP_SPEED_MAX, Nova2Model
from pipeline.robot.simulator.motion import (SERVO_QDD_MAX, SERVO_SETTLED_RAD, MotionAlarm, MotionSegment,
                                              QueuedCommand, follow, joint_segment, movl_segment)

HOME_Q_RAD = np.array([0.0, 0.4684, -1.3719, 0.0, 1.7695, 0.0])  # SRDF home


@dataclass(frozen=True, eq=False)
class SimSnapshot:
    """A consistent copy of the simulated controller's state (SI units)."""

    t: float  # s since start()
    q_rad: np.ndarray  # (6,)
    qd_rad_s: np.ndarray  # (6,)
    robot_mode: int
    powered: bool
    enabled: bool
    estop: bool
    paused: bool
    speed_factor: int
    current_command_id: int
    queue_length: int
    moving: bool
    tool_do: int  # bit0 = tool DO1
    digital_outputs: int  # bit0 = DO1
    alarms: tuple[int, ...]


def set_bit(bits: int, index: int, state: int) -> int:
    """`bits` with output `index` (1-based: bit0 is output 1) set to `state` (0/1)."""
    return (bits & ~(1 << (index - 1))) | (state << (index - 1))


class ControllerState:
    """The state of one simulated Nova 2 controller and how its motion queue advances.

    Not thread-safe: every call is made under the server's lock. Flange poses on the wire; `model`
    gives fk_flange, fk and ik (its TCP only matters through the flange-to-TCP transform).

    `q_ref` is the commanded joint reference; `q` the arm. They are equal except after a ServoJ, when the
    arm follows the reference with limited acceleration (`motion.follow`) until it has caught up with a
    stopped reference (`tracking`); the controller reports RUNNING until then.
    """

    def __init__(self, model: Nova2Model, q0_rad, powered: bool):
        """Args: model: the arm; q0_rad: (6,) starting joints; powered: powered on (RobotMode 4) or off (3)."""
        self.model = model
        self.q_min, self.q_max = np.asarray(Q_MIN, float), np.asarray(Q_MAX, float)
        self.qd_max = np.asarray(QD_MAX, float)
        self.tcp_speed_max = float(TCP_SPEED_MAX)
        probe = np.zeros(6)
        self._T_flange_tcp = np.linalg.inv(model.fk_flange(probe)) @ model.fk(probe)

        self.q = np.asarray(q0_rad, dtype=np.float64).reshape(6).copy()
        self.qd = np.zeros(6)
        self.q_ref = self.q.copy()
        self.qdd_max = SERVO_QDD_MAX.copy()
        self.tracking = False
        self.powered, self.enabled, self.estop, self.paused = bool(powered), False, False, False
        self.speed_factor = 100
        self.queue: collections.deque[QueuedCommand] = collections.deque()
        self.active: MotionSegment | None = None
        self.next_id = 0
        self.current_id = 0
        self.tool_do = 0
        self.do = 0
        self.alarms: list[int] = []

    # -- modes and alarms ------------------------------------------------------------------------

    def mode(self) -> RobotMode:
        """The RobotMode the controller reports now."""
        if self.alarms or self.estop:
            return RobotMode.ERROR
        if not self.powered:
            return RobotMode.POWEROFF
        if not self.enabled:
            return RobotMode.DISABLED
        busy = self.active is not None or bool(self.queue) or self.tracking
        if busy and self.paused:
            return RobotMode.PAUSE
        return RobotMode.RUNNING if busy else RobotMode.ENABLE

    def halt(self) -> None:
        """Stop at once where the arm is: drop the queue and the active motion."""
        self.queue.clear()
        self.active = None
        self.paused = False
        self.qd = np.zeros(6)
        self.q_ref = self.q.copy()
        self.tracking = False

    def alarm(self, *ids: int) -> None:
        """Raise controller alarms: the arm halts and is disabled until ClearError and EnableRobot."""
        for a in ids:
            if a not in self.alarms:
                self.alarms.append(int(a))
        self.halt()
        self.enabled = False

    def set_joints(self, q_rad) -> None:
        """Place the arm at `q_rad` (6,), halting any motion."""
        self.halt()
        self.q = np.asarray(q_rad, dtype=np.float64).reshape(6).copy()
        self.q_ref = self.q.copy()

    # -- motion ----------------------------------------------------------------------------------

    def _limit_alarm(self, q: np.ndarray) -> int | None:
        for j in range(6):
            if q[j] > self.q_max[j] + 1e-9:
                return joint_limit_alarm(j, True)
            if q[j] < self.q_min[j] - 1e-9:
                return joint_limit_alarm(j, False)
        return None

    def _ik_flange(self, T_flange: np.ndarray, seed: np.ndarray):
        return self.model.ik(T_flange @ self._T_flange_tcp, seed)

    def _scale(self, v: float) -> float:
        return self.speed_factor / 100.0 * v / 100.0

    def _begin(self, cmd: QueuedCommand) -> None:
        """Start executing a queued command (or raise the alarm it causes)."""
        self.current_id = cmd.id
        if cmd.kind == "tooldo":
            self.tool_do = set_bit(self.tool_do, *cmd.io)
            return
        if cmd.kind == "do":
            self.do = set_bit(self.do, *cmd.io)
            return
        if cmd.kind == "movl":
            self._begin_movl(cmd)
            return
        q1 = cmd.q
        if cmd.kind == "movj_pose":
            r = self._ik_flange(cmd.T, self.q_ref)
            if not r.reachable:
                self.alarm(ALARM_IK_OUT_OF_RANGE)
                return
            q1 = np.asarray(r.q, dtype=np.float64)
        bad = self._limit_alarm(q1)
        if bad is not None:
            self.alarm(bad)
            return
        dq = np.abs(q1 - self.q_ref)
        if cmd.kind == "servoj":
            over = np.flatnonzero(dq / cmd.t > self.qd_max * (1 + 1e-9))
            if len(over):
                self.alarm(overspeed_alarm(int(over[0])))
                return
            self.active = joint_segment(cmd.id, self.q_ref, q1, cmd.t, servo=True)
            self.tracking = True
            return
        self.active = joint_segment(cmd.id, self.q_ref, q1, float(np.max(dq / (self.qd_max * self._scale(cmd.v)))))

    def _begin_movl(self, cmd: QueuedCommand) -> None:
        lin = cmd.speed_m_s if cmd.speed_m_s is not None else self.tcp_speed_max * self._scale(cmd.v)
        rot = self.qd_max[0] * (cmd.v / 100.0 if cmd.speed_m_s is not None else self._scale(cmd.v))
        try:
            self.active = movl_segment(cmd.id, self.q_ref, self.model.fk_flange(self.q_ref), cmd.T,
                                       self._ik_flange, self._limit_alarm, lin, rot, self.qd_max)
        except MotionAlarm as e:
            self.alarm(e.alarm)

    def step(self, dt: float) -> None:
        """Advance the motion queue (the reference) by dt seconds, then the arm along it."""
        q_before, ref_before = self.q.copy(), self.q_ref.copy()
        remaining = dt
        while self.enabled and not self.paused:
            if self.active is None:
                if not self.queue:
                    break
                self._begin(self.queue.popleft())
                continue
            seg = self.active
            use = min(seg.duration - seg.elapsed, remaining)
            seg.elapsed += use
            remaining -= use
            if seg.elapsed >= seg.duration - 1e-12:
                self.q_ref, self.active = seg.qs[-1].copy(), None
                continue
            self.q_ref = seg.at(seg.elapsed)
            break
        if not self.tracking:
            self.q = self.q_ref.copy()
            self.qd = (self.q - q_before) / dt if dt > 0 else np.zeros(6)
            return
        if not self.enabled or self.paused:  # held where it is (as MovJ / MovL are)
            self.qd = np.zeros(6)
            return
        ref_qd = (self.q_ref - ref_before) / dt if dt > 0 else np.zeros(6)
        self.q, self.qd = follow(self.q, self.qd, self.q_ref, ref_qd, dt, self.qdd_max, self.qd_max)
        if self.active is None and np.all(np.abs(self.q_ref - self.q) <= SERVO_SETTLED_RAD) and \
                np.all(np.abs(self.qd) <= self.qdd_max * max(dt, 1e-3)):
            self.q, self.qd, self.tracking = self.q_ref.copy(), np.zeros(6), False

    # -- what it reports -------------------------------------------------------------------------

    def feedback(self, run_time_s: float) -> Feedback:
        """The feedback packet's fields now; `run_time_s` is the time since the server started."""
        q_deg = np.rad2deg(self.q)
        q_target = self.active.qs[-1] if self.active is not None else self.q_ref
        mode = self.mode()
        moving = (self.active is not None or self.tracking) and not self.paused
        safety = 0xFF & ~((0b1000001 if self.estop else 0) | (0b10000 if moving else 0))
        return Feedback(
            robot_mode=int(mode),
            q_actual=tuple(q_deg.tolist()),
            q_target=tuple(np.rad2deg(q_target).tolist()),
            qd_actual=tuple(np.rad2deg(self.qd).tolist()),
            tool_vector_actual=tuple(T_to_dobot_pose(self.model.fk_flange(self.q)).tolist()),
            tool_vector_target=tuple(T_to_dobot_pose(self.model.fk_flange(q_target)).tolist()),
            current_command_id=self.current_id,
            digital_outputs=self.do,
            speed_scaling=float(self.speed_factor),
            timestamp=int(time.time() * 1000),
            run_time=int(run_time_s * 1000),
            enable_status=int(self.enabled),
            running_status=int(moving),
            error_status=int(mode == RobotMode.ERROR),
            safety_state=safety,
        )

    def snapshot(self, t: float) -> SimSnapshot:
        """A copy of the state; `t` is the time since the server started."""
        return SimSnapshot(
            t=t, q_rad=self.q.copy(), qd_rad_s=self.qd.copy(),
            robot_mode=int(self.mode()), powered=self.powered, enabled=self.enabled,
            estop=self.estop, paused=self.paused, speed_factor=self.speed_factor,
            current_command_id=self.current_id, queue_length=len(self.queue),
            moving=self.active is not None or self.tracking, tool_do=self.tool_do, digital_outputs=self.do,
            alarms=tuple(self.alarms),
        )
