"""`explain`: each counterfactual's numbers on a hand-built selection, then applied to a real trial
through the live-edit path, where the decision must flip as predicted."""

from __future__ import annotations

import math

import numpy as np
import pytest

from emboalign_viz.app.program_edits import ProgramEdit, apply_edit
from emboalign_viz.review import explain
from pipeline.constraints import spatial_cost
from pipeline.core import types as t
from pipeline.core.config import PipelineConfig
from pipeline.graph.trial import Trial

T = 10


def _program() -> t.ConstraintProgram:
    specs = (t.ConstraintSpec("reach", "", "path", 1), t.ConstraintSpec("avoid", "", "path", 1))
    return t.ConstraintProgram(source="", constraints=specs, num_stages=1, stage_bounds=(0.0, 1.0),
                               grasp_keypoint=0, grasp_keypoints=(0,), release_keypoints=(-1,), version=1,
                               parent_version=None, origin="vlm", backend="test")


def _cost(i: int, reach: dict[int, float], avoid: dict[int, float]) -> t.RolloutCost:
    values = np.full((T, 2), -0.01)
    for ts, v in reach.items():
        values[ts, 0] = v
    for ts, v in avoid.items():
        values[ts, 1] = v
    return spatial_cost(_program(), values, np.ones((T, 2), bool), rollout=i)


def _result(costs: dict[int, t.RolloutCost], order: tuple[int, ...], eps: float, accepted: int | None):
    decisions = []
    for rank, i in enumerate(order):
        c = costs.get(i)
        status = "accepted" if i == accepted else ("rejected" if c is not None else "not-lifted")
        decisions.append(t.Decision(i, rank, 0.1 * (rank + 1), c is not None, None if c is None else c.total,
                                    status, status))
    sel = t.Selection(accepted=accepted, decisions=tuple(decisions), eps=eps, order=order,
                      lifted_order=tuple(i for i in order if i in costs), fallback="none", use_diagnostics=False)
    return t.SelectionResult(selection=sel, costs=tuple(costs[i] for i in sorted(costs)))


def test_rejected_rollouts_get_exact_eps_interval_shares_and_toggle():
    # rank order 3, 1, 0, 2; eps 0.01; rollout 0 accepted (0.0049); 3 and 1 rejected before it
    costs = {3: _cost(3, {2: 0.1, 3: 0.05}, {5: 0.2}),  # reach 0.0125, avoid 0.04
             1: _cost(1, {4: 0.2}, {}),  # reach 0.04 only
             0: _cost(0, {7: 0.07}, {})}  # 0.0049
    ex = explain(_result(costs, (3, 1, 0, 2), 0.01, 0), program=_program())
    r3 = ex.rollout(3)
    assert r3.accept_eps == pytest.approx(0.0525)
    assert r3.accept_eps_below is None  # ranked first: any eps >= its cost accepts it
    assert r3.dominant == "avoid" and r3.dominant_timesteps == (5,) and r3.dominant_carried == pytest.approx(1.0)
    assert {s.constraint: round(s.share, 4) for s in r3.shares} == {"avoid": round(0.04 / 0.0525, 4),
                                                                       "reach": round(0.0125 / 0.0525, 4)}
    assert r3.without_dominant_cost == pytest.approx(0.0125)
    assert r3.without_dominant_accepts == 0  # 0.0125 > eps: still rejected, rollout 0 stays accepted
    assert r3.displaces == 0 and r3.displaced_by is None
    assert [a.kind for a in r3.actions] == ["eps"] and r3.actions[0].expect_accepted == 3
    r1 = ex.rollout(1)
    assert r1.accept_eps == pytest.approx(0.04) and r1.accept_eps_below == pytest.approx(0.0525)
    assert r1.dominant == "reach" and r1.without_dominant_cost == 0.0
    assert r1.without_dominant_accepts == 1  # reach off: 3 costs 0.04 > eps, 1 costs 0 -> 1 accepted
    assert [a.kind for a in r1.actions] == ["eps", "disable"] and r1.actions[1].constraint == "reach"
    acc = ex.rollout(0)
    assert acc.margin == pytest.approx(0.01 - 0.0049)
    assert acc.next_in_line == 2 and not acc.next_in_line_lifted  # rollout 2 was never lifted
    assert ex.rollout(2).actions[0].kind == "lift" and ex.rollout(2).cost is None
    assert ex.rollout(1).s_vis_gap_before == pytest.approx(0.1) and ex.rollout(1).neighbours == (3, 0)


def test_timesteps_carrying_most_of_the_dominant_cost():
    c = _cost(0, {1: 0.01, 4: 0.3, 5: 0.2, 8: 0.05}, {})
    ex = explain(_result({0: c}, (0,), 0.001, None), program=_program())
    r = ex.rollout(0)
    assert r.dominant_timesteps == (4, 5)  # 0.09 + 0.04 of 0.1326 = 98%; 4 alone is 68% < 80%
    assert r.dominant_carried == pytest.approx(0.13 / (0.0001 + 0.09 + 0.04 + 0.0025))


def test_blocked_rollout_and_the_displaced_one_say_who():
    costs = {0: _cost(0, {1: 0.1}, {}), 1: _cost(1, {1: 0.2}, {}), 2: _cost(2, {1: 0.01}, {})}
    # lift_all: 2 accepted at rank 0; 0 is within eps too but ranks after it; 1 costs more than 0
    ex = explain(_result(costs, (2, 0, 1), 0.05, 2), program=_program())
    assert ex.rollout(0).displaced_by == 2
    assert ex.rollout(0).blocked_by == 2 and ex.rollout(0).accept_eps is None  # 2 costs less: no eps helps
    assert ex.rollout(1).blocked_by == 2
    assert ex.rollout(2).next_in_line == 0 and ex.rollout(2).next_in_line_lifted
    assert ex.rollout(2).actions[0].expect_accepted is None  # eps just below 2's cost (1e-4) rejects all three


def test_an_errored_rollout_is_never_accepted_by_a_counterfactual():
    bad = t.RolloutCost(rollout=0, total=math.inf, per_constraint={"reach": math.inf, "avoid": 0.0},
                        values=np.full((T, 2), np.nan), violations=(), errors={"reach": "ZeroDivisionError"})
    ex = explain(_result({0: bad}, (0,), 0.01, None), program=_program())
    r = ex.rollout(0)
    assert r.error.startswith("evaluation error") and r.actions == () and r.accept_eps is None


def test_optimizer_binding_and_resolved_constraints():
    trace = t.OptTrace(iterates=np.zeros((3, T, 6)), objective=np.zeros(3),
                       constraint_costs=np.array([[0.5, 0.2, 0.0], [0.1, 0.0, 0.0], [0.05, 0.0, 0.0]]),
                       fidelity=np.zeros(3), constraint_names=("a", "b", "c"), message="ok", success=True,
                       nit=2, nfev=3, njev=2, duration_s=0.0)
    costs = {0: _cost(0, {}, {})}
    ex = explain(_result(costs, (0,), 0.01, 0), program=_program(), trace=trace)
    assert ex.optimizer.binding == ("a",)
    assert [c.status for c in ex.optimizer.constraints] == ["binding", "resolved", "satisfied"]
    assert ex.optimizer.constraints[0].before == 0.5 and ex.optimizer.constraints[0].after == 0.05


# ------------------------------------------------------------------------------------------------
# Applied on a real trial through the live-edit path: the decision flips as predicted
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lifted_trial():
    tr = Trial(PipelineConfig(task="stack", seed=3, n_rollouts=6, n_frames=24, lift_all=True))
    tr.run_all(until="selection")
    yield tr
    tr.close()


def _now(tr):
    res = tr.outputs["selection"]
    return explain(res, tr.program)


def _apply(tr, **edit):
    result = apply_edit(tr, ProgramEdit(**edit), run_stage=tr.run_stage)
    assert result.error is None, result.error
    return tr.accepted_rollout()


def test_counterfactuals_flip_the_decision_when_applied(lifted_trial):
    tr = lifted_trial
    # nothing accepted: every rollout rejected, rank 0 has an exact eps that accepts it
    _apply(tr, eps=1e-12)
    assert tr.accepted_rollout() is None
    ex = _now(tr)
    first = ex.rollouts[0]
    assert first.cost > 1e-12 and first.accept_eps == first.cost
    act = next(a for a in first.actions if a.kind == "eps")
    assert _apply(tr, eps=act.eps) == act.expect_accepted == first.rollout
    # eps just below the accepted rollout's cost: the predicted next rollout (or none) is accepted
    ex = _now(tr)
    below = next(a for a in ex.rollout(first.rollout).actions if a.kind == "eps")
    assert _apply(tr, eps=below.eps) == below.expect_accepted
    assert tr.accepted_rollout() != first.rollout
    # switching the dominant constraint off: set eps to the cost without it, then apply the toggle
    dom, without = first.dominant, first.without_dominant_cost
    assert dom is not None and without < first.cost
    _apply(tr, eps=without)
    ex = _now(tr)
    r = ex.rollout(first.rollout)
    toggles = [a for a in r.actions if a.kind == "disable"]
    if ex.accepted == first.rollout:
        pytest.fail("rank-0 rollout accepted before its dominant constraint was switched off")
    assert toggles and toggles[0].constraint == dom
    assert _apply(tr, disabled=frozenset({dom})) == toggles[0].expect_accepted == first.rollout
    assert not next(c for c in tr.program.constraints if c.name == dom).enabled
    assert len(tr.programs) >= 2  # the toggle is a new version; the old one stays


def test_lift_it_gives_a_never_lifted_rollout_its_numbers():
    from emboalign_viz.app.panels.why import edit_for

    with Trial(PipelineConfig(task="stack", seed=0, n_rollouts=6, n_frames=24)) as tr:
        tr.run_all(until="selection")
        ex = _now(tr)
        unlifted = [w for w in ex.rollouts if not w.lifted]
        if not unlifted:
            pytest.skip("selection lifted every rollout on this trial")
        w = unlifted[0]
        assert w.cost is None and [a.kind for a in w.actions] == ["lift"]
        result = apply_edit(tr, edit_for(w.actions[0], ex.disabled, None), run_stage=tr.run_stage)
        assert result.config_changes == {"lift_all": (False, True)} and "selection" in result.reran
        after = _now(tr).rollout(w.rollout)
        assert after.lifted and after.cost is not None and after.cost == tr.outputs["selection"].cost(w.rollout).total
