"""Eq. 5: rank by s_vis, lift one by one, accept the first within eps; reasons in words and numbers."""

import numpy as np
import pytest

from pipeline.core.context import StageContext
from pipeline.core.types import Diagnostics, Plausibility, RolloutCost, Violation
from pipeline.selection.eq5 import compress_timesteps, rollout_end_effector, select

EPS = 2e-3


def _plaus(s):
    s = np.asarray(s, float)
    return Plausibility(s, s[:, None], np.array([7]), 8, 4, "test")


def _cost(i, total, violations=(), errors=None):
    per = {v.constraint: v.cost for v in violations}
    return RolloutCost(i, total, per, np.zeros((48, 2)), tuple(violations), errors or {})


class Lifter:
    def __init__(self, costs):
        self.costs = costs
        self.calls = []

    def __call__(self, i):
        self.calls.append(i)
        c = self.costs[i]
        if isinstance(c, Exception):
            raise c
        return c


def test_compress_timesteps():
    assert compress_timesteps([31, 32, 33, 47, 5]) == "t=5, 31-33, 47"
    assert compress_timesteps(range(31, 48)) == "t=31-47"
    assert compress_timesteps([]) == ""


def test_sequential_acceptance_lifts_only_what_is_needed():
    viol = Violation("avoid_bottle", tuple(range(31, 48)), 0.021, 0.0051)
    costs = {0: _cost(0, 0.0051, [viol]), 1: _cost(1, 1e-4), 2: _cost(2, 0.0), 3: _cost(3, 0.0)}
    lifter = Lifter(costs)
    progress = []
    sel, got = select(_plaus([0.3, 0.5, 0.1, 0.9]), lifter, EPS, ctx=StageContext(lambda f, t: progress.append(f)))
    # rank order 2 (0.1), 0 (0.3), 1 (0.5), 3 (0.9): rollout 2 is within eps at once
    assert sel.order == (2, 0, 1, 3)
    assert sel.accepted == 2 and lifter.calls == [2] and sel.lifted_order == (2,)
    assert set(got) == {2}
    assert [d.rollout for d in sel.decisions] == [2, 0, 1, 3]
    d0 = sel.decisions[1]
    assert d0.status == "not-lifted" and not d0.lifted and d0.cost is None
    assert d0.reason == "ranked 1 (s_vis=0.3) below the accepted rollout 2 (rank 0); never lifted"
    assert len(progress) == 1

    # the most plausible one violates: it is rejected with which constraint, when, how much
    costs[2] = _cost(2, 0.0051, [viol])
    lifter = Lifter(costs)
    sel, _ = select(_plaus([0.3, 0.5, 0.1, 0.9]), lifter, EPS)
    assert lifter.calls == [2, 0, 1] and sel.accepted == 1
    r = sel.decisions[0].reason
    assert sel.decisions[0].status == "rejected"
    for piece in ("avoid_bottle", "t=31-47", "0.0210 m", "0.0051", "> eps 0.002"):
        assert piece in r, (piece, r)
    assert sel.decisions[2].status == "accepted" and "rank 2" in sel.decisions[2].reason


def test_stable_ties_and_lift_all():
    costs = {i: _cost(i, 0.0) for i in range(3)}
    lifter = Lifter(costs)
    sel, got = select(_plaus([0.2, 0.2, 0.1]), lifter, EPS, lift_all=True)
    assert sel.order == (2, 0, 1) and sel.accepted == 2
    assert lifter.calls == [2, 0, 1] and len(got) == 3
    assert sel.decisions[1].status == "rejected" and "lift_all" in sel.decisions[1].reason


def test_errors_and_exceptions_are_rejections():
    costs = {
        0: _cost(0, float("inf"), errors={"goal": "ZeroDivisionError: division by zero"}),
        1: RuntimeError("depth fit failed"),
        2: _cost(2, 1.0),
    }
    sel, got = select(_plaus([0.1, 0.2, 0.3]), Lifter(costs), EPS)
    assert sel.accepted is None
    assert "constraint error" in sel.decisions[0].reason and "ZeroDivisionError" in sel.decisions[0].reason
    assert "depth fit failed" in sel.decisions[1].reason
    assert all(d.status == "rejected" for d in sel.decisions)


def test_fallback_min_cost():
    costs = {0: _cost(0, 0.5), 1: _cost(1, 0.01), 2: _cost(2, float("inf"), errors={"c": "boom"})}
    sel, _ = select(_plaus([0.1, 0.2, 0.3]), Lifter(costs), EPS, fallback="min-cost")
    assert sel.accepted == 1
    d = sel.decisions[1]
    assert d.status == "fallback" and "fallback min-cost" in d.reason and "0.01" in d.reason
    with pytest.raises(ValueError, match="fallback"):
        select(_plaus([0.1]), Lifter(costs), EPS, fallback="best")


def test_diagnostics_reject_without_lifting():
    diag = {
        0: Diagnostics(0, 0.2, np.zeros(48), 0.0),
        1: Diagnostics(1, 0.01, np.zeros(48), 9.5),
        2: Diagnostics(2, 0.01, np.zeros(48), 1.0),
    }
    costs = {i: _cost(i, 0.0) for i in range(3)}
    lifter = Lifter(costs)
    sel, _ = select(_plaus([0.1, 0.2, 0.3]), lifter, EPS, diagnostics=diag, use_diagnostics=True)
    assert sel.accepted == 2 and lifter.calls == [2]
    assert "first-frame error 0.200 > limit 0.080" in sel.decisions[0].reason
    assert "camera motion 9.5 px > limit 6.0 px" in sel.decisions[1].reason
    # off by default: the diagnostics are shown, not used
    sel, _ = select(_plaus([0.1, 0.2, 0.3]), Lifter(costs), EPS, diagnostics=diag)
    assert sel.accepted == 0


def test_rollout_end_effector():
    T = 5
    xyz = np.zeros((T, 4, 3))
    xyz[:, 2:, 0] = np.linspace(0, 0.2, T)[:, None]  # object 7 (keypoints 2, 3) moves
    xyz[:, 3, 1] = 0.1
    ee = rollout_end_effector(xyz, 1)
    np.testing.assert_allclose(ee, xyz[:, 1])
    ee = rollout_end_effector(xyz, None, np.array([4, 4, 7, 7]))
    np.testing.assert_allclose(ee, xyz[:, 2:].mean(axis=1))
    valid = np.ones((T, 4), bool)
    valid[2, 3] = False
    ee = rollout_end_effector(xyz, None, np.array([4, 4, 7, 7]), valid=valid)
    np.testing.assert_allclose(ee[2], xyz[2, 2])
    with pytest.raises(ValueError, match="moving_hint"):
        rollout_end_effector(xyz, None, np.array([1, 2]))
