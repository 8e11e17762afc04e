"""What would change the decision: exact counterfactuals of Eq. 5 from the stored costs.

Eq. 5 accepts the first rollout, in ascending s_vis, whose cost is <= eps. Everything here follows
from that rule and the costs the selection stage stored, with no re-run:

- a rejected rollout i of cost c_i is accepted at eps exactly when c_i <= eps and every rollout
  ranked before it costs more than eps; so the eps that accept it are [c_i, min of the earlier costs),
  and the smallest is c_i itself (empty when an earlier rollout costs no more than c_i);
- switching a constraint off removes its term from every rollout's sum (`spatial_cost` sums the
  terms with `math.fsum`, and a switched-off constraint's term is 0), so the new costs are known for
  every lifted rollout, and Eq. 5 is applied to them again;
- a rollout whose evaluation raised, or that failed the diagnostics limits, stays rejected under
  any eps or toggle, and says so.

`explain` gives one `RolloutWhy` per rollout and an `OptimizerWhy`, each with sentences for people
and `Action`s (an eps, a toggle, a lift) that the app's "try it" applies through the live-edit path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.core.types import ConstraintProgram, OptTrace, RolloutCost, SelectionResult
from pipeline.selection.eq5 import format_runs

# The share of a constraint's cost that "the timesteps that carry most of it" cover.
CARRY_SHARE = 0.8
# An optimizer constraint cost at or below this is satisfied (the hinge is 0 up to round-off).
SATISFIED_COST = 1e-12


@dataclass(frozen=True)
class Action:
    """A counterfactual the app can apply: "eps" (value), "disable" (constraint) or "lift"."""

    kind: str
    label: str
    eps: float | None = None
    constraint: str | None = None
    expect_accepted: int | None = None  # the rollout Eq. 5 then accepts (None: none, or unknown for "lift")


@dataclass(frozen=True)
class Share:
    """One constraint's part of a rollout's cost."""

    constraint: str
    cost: float
    share: float  # of the rollout's total (0 when the total is 0)
    timesteps: tuple[int, ...]  # in scope with a positive value


@dataclass(frozen=True)
class RolloutWhy:
    """Why rollout `rollout` got its decision, and what would change it."""

    rollout: int
    rank: int
    status: str  # the stored decision: "accepted" | "rejected" | "not-lifted" | "fallback"
    s_vis: float
    s_vis_gap_before: float | None  # s_vis minus the one ranked just before (None at rank 0)
    s_vis_gap_after: float | None  # the one ranked just after minus this s_vis (None at the last rank)
    neighbours: tuple[int | None, int | None]  # rollouts ranked just before and after
    lifted: bool
    cost: float | None
    error: str | None  # an evaluation error or failed diagnostics: no eps or toggle accepts it
    shares: tuple[Share, ...] = ()  # worst first
    dominant: str | None = None
    dominant_timesteps: tuple[int, ...] = ()  # the fewest timesteps carrying CARRY_SHARE of its cost
    dominant_carried: float = 0.0  # the share of the dominant constraint's cost they carry
    accept_eps: float | None = None  # the smallest eps that accepts it (None: no eps does)
    accept_eps_below: float | None = None  # ... and eps must stay below this (None: no upper end)
    blocked_by: int | None = None  # no eps accepts it: this earlier rollout is accepted first
    without_dominant_cost: float | None = None
    without_dominant_accepts: int | None = None  # what Eq. 5 accepts with the dominant constraint off
    displaces: int | None = None  # accepting it would displace this (currently accepted) rollout
    displaced_by: int | None = None  # the accepted rollout, ranked before it, that Eq. 5 stops at
    margin: float | None = None  # accepted: eps - cost
    next_in_line: int | None = None  # accepted: who Eq. 5 takes if this one is rejected
    next_in_line_lifted: bool = False
    sentences: tuple[str, ...] = ()
    actions: tuple[Action, ...] = ()


@dataclass(frozen=True)
class ConstraintChange:
    """One constraint's cost at xi0 and at the optimizer's last iterate."""

    constraint: str
    before: float
    after: float
    status: str  # "binding" (still costs at the end) | "resolved" (cost -> 0) | "satisfied" (0 throughout)


@dataclass(frozen=True)
class OptimizerWhy:
    """Which constraints are binding at the optimizer's end."""

    constraints: tuple[ConstraintChange, ...]
    binding: tuple[str, ...]
    iterations: int
    message: str
    sentences: tuple[str, ...] = ()


@dataclass(frozen=True)
class Explanation:
    """Every rollout's `RolloutWhy`, by rank, and the optimizer's `OptimizerWhy` (None before optimize)."""

    eps: float
    accepted: int | None
    rollouts: tuple[RolloutWhy, ...]
    optimizer: OptimizerWhy | None
    disabled: tuple[str, ...] = ()  # constraints already switched off in the program
    notes: tuple[str, ...] = field(default_factory=tuple)

    def rollout(self, i: int) -> RolloutWhy:
        """The explanation of rollout i."""
        for r in self.rollouts:
            if r.rollout == i:
                return r
        raise KeyError(f"rollout {i}: expected one of {sorted(r.rollout for r in self.rollouts)}")


def _g(x: float) -> str:
    return f"{x:.4g}"


def _broken(cost: RolloutCost | None, reason: str) -> str | None:
    """Why no eps or toggle can accept this rollout (None when its cost decides)."""
    if reason.startswith("rejected by diagnostics"):
        return reason.split(";")[0].split("(")[0].strip().removeprefix("rejected by ")
    if cost is None:
        return None
    if cost.errors:
        return "evaluation error: " + "; ".join(f"{k}: {v}" for k, v in sorted(cost.errors.items()))
    if not math.isfinite(cost.total):
        return "the cost is not finite"
    return None


def _walk(order: list[int], totals: dict[int, float], eps: float, broken: set[int]) -> tuple[int | None, bool]:
    """Eq. 5 over `order`: (the rollout it accepts, True), or (the first never-lifted rollout it would have
    to lift, False); (None, True) when none is accepted."""
    for i in order:
        if i in broken:
            continue
        if i not in totals:
            return i, False
        if totals[i] <= eps:
            return i, True
    return None, True


def _eq5(order: list[int], totals: dict[int, float], eps: float, broken: set[int]) -> int | None:
    """Eq. 5 over the lifted rollouts only: the first in rank order with cost <= eps (None when none)."""
    return _walk([i for i in order if i in totals], totals, eps, broken)[0]


def _timesteps_carrying(cost: RolloutCost, column: int, timesteps: tuple[int, ...]) -> tuple[tuple[int, ...], float]:
    """The fewest timesteps whose squared hinges carry CARRY_SHARE of a constraint's cost, and their share."""
    if not timesteps:
        return (), 0.0
    ts = np.asarray(timesteps, dtype=int)
    h = np.maximum(np.asarray(cost.values, dtype=np.float64)[ts, column], 0.0) ** 2
    total = float(h.sum())
    if total <= 0.0:
        return (), 0.0
    order = np.argsort(-h, kind="stable")
    cum = np.cumsum(h[order])
    n = int(np.searchsorted(cum, CARRY_SHARE * total * (1 - 1e-12))) + 1
    picked = tuple(sorted(int(t) for t in ts[order[:n]]))
    return picked, float(cum[n - 1] / total)


def _shares(cost: RolloutCost) -> tuple[Share, ...]:
    ts = {v.constraint: v.timesteps for v in cost.violations}
    tot = cost.total if math.isfinite(cost.total) and cost.total > 0 else 0.0
    out = [Share(n, float(c), float(c / tot) if tot else 0.0, ts.get(n, ())) for n, c in cost.per_constraint.items()]
    return tuple(sorted(out, key=lambda s: (-s.cost, s.constraint)))


def _without(cost: RolloutCost, name: str) -> float:
    """The rollout's total with constraint `name` switched off, summed as `spatial_cost` sums it."""
    return math.fsum(0.0 if n == name else float(c) for n, c in cost.per_constraint.items())


def explain(result: SelectionResult, program: ConstraintProgram | None = None,
            trace: OptTrace | None = None) -> Explanation:
    """Counterfactuals of every rollout of a selection, from its stored costs (see the module docstring).

    Args:
        result: the selection stage's output (decisions and the costs of the lifted rollouts).
        program: the program the costs were computed with (its switched-off constraints, its columns).
        trace: the optimizer's trace, for `OptimizerWhy` (None: not optimized yet).
    """
    sel = result.selection
    eps = float(sel.eps)
    order = list(sel.order)
    decisions = {d.rollout: d for d in sel.decisions}
    costs = {c.rollout: c for c in result.costs}
    totals = {i: float(c.total) for i, c in costs.items()}
    broken = {i for i, d in decisions.items() if _broken(costs.get(i), d.reason) is not None}
    accepted = sel.accepted
    columns = list(program.names) if program is not None else []
    disabled = tuple(c.name for c in program.constraints if not c.enabled) if program is not None else ()
    eq5_now = _eq5(order, totals, eps, broken)
    notes = []
    if sel.fallback == "min-cost":
        notes.append("fallback min-cost is on: when no rollout meets eps the cheapest lifted one is taken")
    if eq5_now != accepted and sel.fallback != "min-cost":
        notes.append(f"Eq. 5 over the stored costs gives {eq5_now}, the stored selection {accepted}")
    whys = []
    for rank, i in enumerate(order):
        d = decisions[i]
        before = order[rank - 1] if rank > 0 else None
        after = order[rank + 1] if rank + 1 < len(order) else None
        gap_b = d.s_vis - decisions[before].s_vis if before is not None else None
        gap_a = decisions[after].s_vis - d.s_vis if after is not None else None
        base = dict(rollout=i, rank=rank, status=d.status, s_vis=d.s_vis, s_vis_gap_before=gap_b,
                    s_vis_gap_after=gap_a, neighbours=(before, after))
        vis = _vis_sentence(i, rank, d.s_vis, before, gap_b, after, gap_a)
        cost = costs.get(i)
        if cost is None:
            err = _broken(None, d.reason)
            why = "never lifted" + (f" ({err})" if err else "") + ": its cost is unknown"
            acts = () if err else (Action("lift", f"lift rollout {i} (and every rollout: lift_all)"),)
            whys.append(RolloutWhy(**base, lifted=False, cost=None, error=err,
                                   sentences=(why + "; lift it to get its numbers." if acts else why + ".", vis),
                                   actions=acts))
            continue
        err = _broken(cost, d.reason)
        shares = _shares(cost)
        if err is not None:
            whys.append(RolloutWhy(**base, lifted=True, cost=totals[i], error=err, shares=shares,
                                   sentences=(f"rejected for {err}; no eps or toggle accepts it.", vis)))
            continue
        whys.append(_why_lifted(i, rank, base, cost, shares, order, totals, costs, broken, eps, accepted,
                                columns, vis))
    opt = optimizer_why(trace) if trace is not None else None
    return Explanation(eps=eps, accepted=accepted, rollouts=tuple(whys), optimizer=opt, disabled=disabled,
                       notes=tuple(notes))


def _vis_sentence(i, rank, s, before, gap_b, after, gap_a) -> str:
    parts = [f"s_vis {_g(s)} ranks {rank}"]
    if before is not None:
        parts.append(f"{_g(gap_b)} above rollout {before}")
    if after is not None:
        parts.append(f"{_g(gap_a)} below rollout {after}")
    return ", ".join(parts) + "."


def _why_lifted(i, rank, base, cost, shares, order, totals, costs, broken, eps, accepted, columns, vis) -> RolloutWhy:
    c = totals[i]
    earlier = [j for j in order[:rank] if j in totals and j not in broken]
    later = [j for j in order[rank + 1:]]
    dom = shares[0] if shares and shares[0].cost > 0 else None
    dom_ts, carried = ((), 0.0)
    if dom is not None and dom.constraint in columns:
        dom_ts, carried = _timesteps_carrying(cost, columns.index(dom.constraint), dom.timesteps)
    sentences: list[str] = []
    actions: list[Action] = []
    kw: dict = {}
    share_text = ", ".join(f"{s.constraint} {s.share:.0%}" for s in shares if s.cost > 0)
    if accepted == i:
        margin = eps - c
        nxt, nxt_lifted = _walk(later, totals, eps, broken)
        nxt_lifted = nxt_lifted and nxt is not None
        kw.update(margin=margin, next_in_line=nxt, next_in_line_lifted=nxt_lifted)
        sentences.append(f"accepted: cost {_g(c)} is {_g(margin)} under eps {_g(eps)}.")
        if nxt is None:
            sentences.append("next in line: none; rejecting it leaves no rollout within eps.")
        elif nxt_lifted:
            sentences.append(f"next in line: rollout {nxt} (cost {_g(totals[nxt])}).")
        else:
            sentences.append(f"next in line: rollout {nxt}, never lifted, so its cost is unknown.")
        if c > 0:
            below = max(c * (1 - 1e-9), np.nextafter(c, -np.inf))
            take, known = _walk(order, totals, below, broken)
            actions.append(Action("eps", f"eps {_g(below)}: just below its cost", eps=float(below),
                                  expect_accepted=take if known else None))
        if dom is not None:
            kw.update(without_dominant_cost=_without(cost, dom.constraint))
    else:
        blockers = [j for j in earlier if totals[j] <= c]
        if blockers:
            kw["blocked_by"] = blockers[0]
            sentences.append(f"no eps accepts it: rollout {blockers[0]} ranks before it at cost "
                             f"{_g(totals[blockers[0]])} <= {_g(c)}, so Eq. 5 stops there first.")
        else:
            upper = min((totals[j] for j in earlier), default=None)
            kw.update(accept_eps=c, accept_eps_below=upper)
            rng = f"any eps in [{_g(c)}, {_g(upper)})" if upper is not None else f"any eps >= {_g(c)}"
            sentences.append(f"{'rejected' if c > eps else 'within eps'}: cost {_g(c)} vs eps {_g(eps)}; "
                             f"{rng} accepts it.")
            if c > eps or (accepted is not None and order.index(accepted) < rank):
                actions.append(Action("eps", f"eps {_g(c)}: accept rollout {i}", eps=c, expect_accepted=i))
        if accepted is not None and order.index(accepted) < rank:
            kw["displaced_by"] = accepted
            sentences.append(f"displaced by rollout {accepted}, ranked {order.index(accepted)}, accepted first.")
        elif accepted is not None:
            kw["displaces"] = accepted
            sentences.append(f"accepting it would displace rollout {accepted} (ranked {order.index(accepted)}).")
        if dom is not None:
            new = {j: _without(costs[j], dom.constraint) for j in totals}
            take, known = _walk(order, new, eps, broken)
            take = take if known else None
            kw.update(without_dominant_cost=new[i], without_dominant_accepts=take)
            if take == i:
                sentences.append(f"with {dom.constraint} off its cost is {_g(new[i])} <= eps: accepted.")
                actions.append(Action("disable", f"switch {dom.constraint} off", constraint=dom.constraint,
                                      expect_accepted=i))
            elif new[i] <= eps and take is not None:
                sentences.append(f"with {dom.constraint} off its cost is {_g(new[i])} <= eps, but rollout "
                                 f"{take} ranks first and is accepted instead.")
            else:
                sentences.append(f"with {dom.constraint} off its cost is still {_g(new[i])} > eps.")
    if dom is not None:
        where = ("t=" + format_runs(dom_ts)) if dom_ts else "no timestep"
        sentences.insert(1, f"dominant: {dom.constraint}, {dom.share:.0%} of the cost; {where} carry "
                            f"{carried:.0%} of it. Shares: {share_text}.")
        kw.update(dominant=dom.constraint, dominant_timesteps=dom_ts, dominant_carried=carried)
    sentences.append(vis)
    return RolloutWhy(**base, lifted=True, cost=c, error=None, shares=shares, sentences=tuple(sentences),
                      actions=tuple(actions), **kw)


def optimizer_why(trace: OptTrace) -> OptimizerWhy:
    """Each constraint's cost at xi0 (row 0) and at the last iterate; binding = it still costs at the end."""
    cc = np.asarray(trace.constraint_costs, dtype=np.float64)
    rows = []
    for j, name in enumerate(trace.constraint_names):
        before, after = float(cc[0, j]), float(cc[-1, j])
        status = "binding" if after > SATISFIED_COST else ("resolved" if before > SATISFIED_COST else "satisfied")
        rows.append(ConstraintChange(name, before, after, status))
    binding = tuple(r.constraint for r in rows if r.status == "binding")
    resolved = [r.constraint for r in rows if r.status == "resolved"]
    sents = []
    if binding:
        sents.append("binding at the end (still costing, held by the fidelity term): "
                     + ", ".join(f"{r.constraint} {_g(r.before)} -> {_g(r.after)}" for r in rows if r.status == "binding"))
    else:
        sents.append("no constraint costs anything at the end.")
    if resolved:
        sents.append("resolved by the optimizer: " + ", ".join(resolved))
    return OptimizerWhy(constraints=tuple(rows), binding=binding, iterations=int(cc.shape[0] - 1),
                        message=trace.message, sentences=tuple(sents))
