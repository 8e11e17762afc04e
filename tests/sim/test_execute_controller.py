"""The simulated-controller verdict goes through the same contact check: `execution_from_dispatch` judges
the executed joint stream's TCP poses, resampled at the ServoJ period, with `pipeline.sim.execute` and
the dispatch's own times."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.core.config import SERVO_PERIOD_S
from pipeline.core.types import Grasp
from pipeline.execute.controller import execution_from_dispatch
from pipeline.robot.dispatch import DispatchRecord
from pipeline.robot.model import Nova2Model
from pipeline.robot.simulator import HOME_Q_RAD
from tests.sim.test_execute import oracle

FEEDBACK_S = 0.008  # the feedback stream's period in this hand-made record


@pytest.fixture(scope="module")
def model() -> Nova2Model:
    return Nova2Model()


def _record(model: Nova2Model, T_path: np.ndarray, duration_s: float, t_hold: float = 0.5) -> DispatchRecord:
    """A completed dispatch whose arm went through the TCP poses `T_path` in `duration_s`, the gripper
    closed at `t_hold` (the arm still at the first pose) and opened at the end."""
    start = model.ik(T_path[0], HOME_Q_RAD)
    assert start.reachable, start.reason
    ik = model.ik_path(T_path, start.q)
    assert ik.reachable.all() and ik.pos_err_m.max() < 1e-4, ik.reasons
    t_way = t_hold + np.linspace(0.0, duration_s, len(T_path))
    t_fb = np.arange(0.0, t_way[-1] + 0.2, FEEDBACK_S)
    q_fb = np.stack([np.interp(t_fb, t_way, ik.q[:, j]) for j in range(6)], axis=1)
    return DispatchRecord(outcome="completed", reason="", t_sent=t_way, q_sent=ik.q, t_feedback=t_fb,
                          q_feedback=q_fb, mode_feedback=np.full(len(t_fb), 7), tracking_error_rad=np.zeros(len(t_fb)),
                          gripper_events=[(t_hold, 1), (float(t_way[-1]), 0)], planned_t=t_way, planned_q=ik.q)


def _trial(T_grasp: np.ndarray, name: str) -> SimpleNamespace:
    grasp = Grasp(T_world_grasp=T_grasp, width=0.04, quality=1.0, object_name=name, contacts=np.zeros((2, 3)),
                  candidates=1, backend="test")
    return SimpleNamespace(outputs={"grasp": grasp})


def _line(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    out = np.repeat(a[None], n, axis=0)
    out[:, :3, 3] = a[:3, 3] + np.linspace(0.0, 1.0, n)[:, None] * (b[:3, 3] - a[:3, 3])
    return out


def test_a_clean_stream_succeeds_and_is_judged_at_the_servo_period(model):
    w, ee, T_grasp = oracle("stack")
    rec = _record(model, ee, duration_s=4.0)
    ex = execution_from_dispatch(_trial(T_grasp, "green_block"), rec, "simulated-controller", w)
    assert ex.verdict.success, ex.verdict.reason
    motion = ex.record["tabletop"]["motion"]
    assert motion["timing"] == "given" and motion["servo_period_s"] == SERVO_PERIOD_S
    t_pose = motion["t_pose_s"]
    assert t_pose[0] == pytest.approx(0.5) and np.diff(t_pose).max() == pytest.approx(SERVO_PERIOD_S, abs=1e-9)
    assert "nothing enters another body by more than 5 mm" in ex.verdict.reason


def test_a_stream_that_sweeps_the_held_block_through_another_fails_with_the_dispatch_time(model):
    w, _, T_grasp = oracle("stack")
    red = w.obj("red_block").pose[:3, 3]
    lift = T_grasp.copy()
    lift[2, 3] += 0.03  # the green block's bottom 1.5 cm below the red block's top
    across = lift.copy()
    across[:2, 3] = (red[0], red[1] - 0.12)
    path = np.concatenate([_line(T_grasp, lift, 4), _line(lift, across, 30)[1:]])
    rec = _record(model, path, duration_s=3.0)
    ex = execution_from_dispatch(_trial(T_grasp, "green_block"), rec, "simulated-controller", w)
    assert not ex.verdict.success
    pen = {(c["a"], c["b"]): c for c in ex.record["tabletop"]["contacts"] if c["kind"] == "penetration"}
    c = pen[("green_block", "red_block")]
    overlap = w.obj("red_block").height() - 0.03
    assert c["max_depth"] == pytest.approx(overlap, abs=0.003)
    # The time is the dispatch's: the block reaches the red one about two thirds of the way across.
    assert 0.5 + 0.3 < c["t_s"] < 0.5 + 3.0
    assert f"green_block enters red_block by {round(c['max_depth'] * 1000)} mm at t={c['t_s']:.2f} s" in ex.verdict.reason
