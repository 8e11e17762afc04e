"""Time scopes and the spatial cost of Eq. 2: squared hinges of the constraint values, summed over each scope.

A path constraint counts at every timestep of its stage's window, a goal constraint at the window's
last timestep (or every timestep, in the "uniform" mode of Eq. 2 as printed).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.core.types import ConstraintProgram, RolloutCost, Violation

SCOPE_MODES = ("scoped", "uniform")


def stage_windows(program: ConstraintProgram, T: int) -> list[tuple[int, int]]:
    """[start, stop) timestep window of each stage; every window holds at least one timestep."""
    edges = [int(round(b * T)) for b in program.stage_bounds]
    edges[0], edges[-1] = 0, T
    out = []
    for lo, hi in zip(edges, edges[1:]):
        lo = min(max(lo, 0), T - 1)
        out.append((lo, min(max(hi, lo + 1), T)))
    return out


def scope_mask(program: ConstraintProgram, T: int, mode: str = "scoped") -> np.ndarray:
    """Which timesteps count for each constraint.

    Args:
        program: The constraint program.
        T: Number of timesteps.
        mode: "scoped": a path constraint counts at every timestep of its stage's window, a goal
            constraint at the window's last timestep. "uniform": every timestep (Eq. 2 as printed).

    Returns:
        (T, C) bool. A disabled constraint is False everywhere.
    """
    if mode not in SCOPE_MODES:
        raise ValueError(f"scope_mask: mode must be one of {SCOPE_MODES}, got {mode!r}")
    if T < 1:
        raise ValueError(f"scope_mask: T must be >= 1, got {T}")
    windows = stage_windows(program, T)
    mask = np.zeros((T, len(program.constraints)), dtype=bool)
    for c, spec in enumerate(program.constraints):
        if not spec.enabled:
            continue
        if mode == "uniform" or spec.scope == "uniform":
            mask[:, c] = True
            continue
        lo, hi = windows[min(max(spec.stage, 1), len(windows)) - 1]
        if spec.scope == "path":
            mask[lo:hi, c] = True
        else:
            mask[hi - 1, c] = True
    return mask


def spatial_cost(
    program: ConstraintProgram,
    values: np.ndarray,
    mask: np.ndarray,
    rollout: int = -1,
    errors: dict[str, str] | None = None,
) -> RolloutCost:
    """Eq. 2: the sum over constraints of the squared hinges max(0, v)^2 over the timesteps in scope.

    A constraint with a NaN value (it failed to evaluate) at a timestep in its scope counts as
    violated: its cost and the total are inf, and `errors` says which constraint and why. NaN
    outside the scope is reported in `errors` but costs nothing.

    Args:
        program: The program whose constraints label the columns.
        values: (T, C) raw constraint values, <= 0 satisfied, NaN where evaluation failed.
        mask: (T, C) bool from `scope_mask`.
        rollout: Rollout index recorded in the result.
        errors: Evaluation errors by constraint name (e.g. `EvalResult.errors`), merged in.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise ValueError(f"Shape of values should be (T, {len(program.names)}), got {values.shape}.")
    return spatial_costs(program, values[None], mask, [rollout], errors)[0]


def spatial_costs(
    program: ConstraintProgram,
    values: np.ndarray,
    mask: np.ndarray,
    rollouts: list[int] | None = None,
    errors: dict[str, str] | None = None,
) -> list[RolloutCost]:
    """`spatial_cost` of N rollouts at once: values (N, T, C), one mask (T, C) for all of them."""
    values = np.asarray(values, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    names = program.names
    if values.ndim != 3 or values.shape[2] != len(names):
        raise ValueError(f"Shape of values should be (N, T, {len(names)}), got {values.shape}.")
    if mask.shape != values.shape[1:]:
        raise ValueError(f"Shape of mask should be {values.shape[1:]}, got {mask.shape}.")
    n, T, C = values.shape
    rollouts = list(range(n)) if rollouts is None else list(rollouts)
    failed = np.isnan(values)
    any_failed = bool(failed.any())
    if any_failed:
        scoped = np.where(mask[None] & ~failed, values, -np.inf)  # (N, T, C)
        failed_any = failed.any(axis=1).tolist()
        failed_in = (failed & mask[None]).any(axis=1)
        failed_in_any = failed_in.any(axis=1).tolist()
        failed_in = failed_in.tolist()
        failed_row = failed.any(axis=(1, 2)).tolist()
    else:  # the common case, with fewer passes over the values
        scoped = np.where(mask[None], values, -np.inf)
        failed_row = [False] * n
    hinge = np.maximum(scoped, 0.0)
    cost = np.sum(hinge * hinge, axis=1).tolist()  # (N, C)
    positive = scoped > 0
    vmax = scoped.max(axis=1).tolist() if T else np.full((n, C), -np.inf).tolist()
    # Timesteps in scope with a positive value, of every (rollout, constraint), from one nonzero().
    ii, cc, tt = np.nonzero(positive.transpose(0, 2, 1))
    where: list[list[tuple[int, tuple[int, ...]]]] = [[] for _ in range(n)]  # per rollout: (c, ts), c ascending
    if ii.size:
        flat = ii * C + cc
        cut = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        heads = np.concatenate(([0], cut)).tolist()
        ends = heads[1:] + [int(flat.size)]
        flat_l, tt_l = flat.tolist(), tt.tolist()
        for a, b in zip(heads, ends):
            i, c = divmod(flat_l[a], C)
            where[i].append((c, tuple(tt_l[a:b])))
    out = []
    for i in range(n):
        ci, vi = cost[i], vmax[i]
        if not failed_row[i]:  # the common case: every value present
            per = dict(zip(names, ci))
            violations = [Violation(names[c], ts, vi[c], ci[c]) for c, ts in where[i]]
            total = math.fsum(ci)
            out.append(
                RolloutCost(
                    rollout=rollouts[i], total=total, per_constraint=per, values=values[i].copy(),
                    violations=tuple(violations), errors={},
                )
            )
            continue
        per = {}
        violations = []
        errs: dict[str, str] = {}
        fa, fi = failed_any[i], failed_in[i]
        ts_of = dict(where[i])
        for c, name in enumerate(names):
            if fa[c]:
                why = (errors or {}).get(name) or f"{name}: no value (NaN)"
                if fi[c]:
                    ts = np.flatnonzero(failed[i, :, c] & mask[:, c])
                    errs[name] = f"{why} -> counted as violated (cost inf) at t = {_ts(ts)}"
                    per[name] = math.inf
                    violations.append(Violation(name, tuple(ts.tolist()), math.inf, math.inf))
                    continue
                errs[name] = f"{why} at t = {_ts(np.flatnonzero(failed[i, :, c]))} (outside its scope; not counted)"
            per[name] = ci[c]
            ts = ts_of.get(c)
            if ts is not None:
                violations.append(Violation(name, ts, vi[c], ci[c]))
        total = math.fsum(per.values()) if not failed_in_any[i] else math.inf
        out.append(
            RolloutCost(
                rollout=rollouts[i], total=total, per_constraint=per, values=values[i].copy(),
                violations=tuple(violations), errors=errs,
            )
        )
    return out


def _ts(ts: np.ndarray) -> str:
    s = ", ".join(str(int(t)) for t in ts[:8])
    return s + (f", ... ({ts.size} timesteps)" if ts.size > 8 else "")
