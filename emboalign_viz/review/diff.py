"""What changed between two runs: two stored sessions, or two selection versions of one session.

`diff_trials(a, b)` compares the stored outputs only: each rollout's decision (with both reasons), its
cost per constraint and its s_vis, the trajectories (xi0 and xi*: position and rotation distance per
timestep), the verdicts, and which stages ran with other inputs or backends (their stored input
fingerprints). Two runs of different tasks or scenes are refused (`DiffError`): their rollouts and
keypoints do not correspond.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from emboalign_viz.review.stored import StoredTrial, verdict_of
from pipeline.core.types import STAGES


class DiffError(ValueError):
    """The two runs cannot be compared (different task or scene)."""


@dataclass(frozen=True)
class RolloutChange:
    rollout: int
    status: tuple[str | None, str | None]  # in A, in B
    reason: tuple[str | None, str | None]
    cost: tuple[float | None, float | None]
    s_vis: tuple[float | None, float | None]
    per_constraint: dict[str, tuple[float | None, float | None]] = field(default_factory=dict)

    @property
    def decision_changed(self) -> bool:
        return self.status[0] != self.status[1]


@dataclass(frozen=True)
class TrajectoryDistance:
    name: str  # "xi0" | "xi*"
    position_max_m: float
    position_mean_m: float
    rotation_max_deg: float
    rotation_mean_deg: float


@dataclass(frozen=True)
class TrialDiff:
    a: str
    b: str
    task: str
    accepted: tuple[int | None, int | None]
    eps: tuple[float | None, float | None]
    rollouts: tuple[RolloutChange, ...]
    trajectories: tuple[TrajectoryDistance, ...]
    verdicts: tuple[str | None, str | None]
    success: tuple[bool | None, bool | None]
    stages_differ: tuple[str, ...]  # stages whose stored input fingerprint or backend differ
    constraints_only_in: tuple[tuple[str, ...], tuple[str, ...]] = ((), ())
    notes: tuple[str, ...] = ()

    @property
    def flipped(self) -> tuple[RolloutChange, ...]:
        return tuple(r for r in self.rollouts if r.decision_changed)


def _scene_key(st: StoredTrial) -> str:
    obs = st.get("observation")
    if obs is None:
        return f"{st.task}|{st.seed}"
    h = hashlib.sha1(np.ascontiguousarray(obs.rgb).tobytes()).hexdigest()[:12]
    return f"{obs.task or st.task}|{obs.instruction}|{h}"


def _check_comparable(a: StoredTrial, b: StoredTrial) -> None:
    if a.task != b.task:
        raise DiffError(f"{a.label} is task {a.task!r} and {b.label} is task {b.task!r}: only runs of one task "
                        f"and scene can be compared")
    ka, kb = _scene_key(a), _scene_key(b)
    if ka != kb:
        raise DiffError(f"{a.label} and {b.label} are different scenes (their observations differ: "
                        f"{ka.split('|')[-1]} vs {kb.split('|')[-1]}; seeds {a.seed} and {b.seed}): their rollouts and "
                        f"keypoints do not correspond")


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    rel = np.einsum("tji,tjk->tik", Ra, Rb)
    c = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(c))


def trajectory_distance(name: str, Ta: np.ndarray, Tb: np.ndarray) -> TrajectoryDistance:
    """Per-timestep distance of two (T, 4, 4) gripper trajectories: position (m) and rotation angle (deg)."""
    Ta, Tb = np.asarray(Ta, dtype=np.float64), np.asarray(Tb, dtype=np.float64)
    if Ta.shape != Tb.shape:
        raise DiffError(f"{name}: the trajectories have {Ta.shape[0]} and {Tb.shape[0]} timesteps")
    dp = np.linalg.norm(Ta[:, :3, 3] - Tb[:, :3, 3], axis=1)
    dr = _rotation_deg(Ta[:, :3, :3], Tb[:, :3, :3])
    return TrajectoryDistance(name, float(dp.max()), float(dp.mean()), float(dr.max()), float(dr.mean()))


def _decisions(st: StoredTrial) -> dict[int, object]:
    sel = st.get("selection")
    return {} if sel is None else {d.rollout: d for d in sel.selection.decisions}


def diff_trials(a: StoredTrial, b: StoredTrial) -> TrialDiff:
    """Compare two stored runs of one task and scene (see the module docstring)."""
    _check_comparable(a, b)
    da, db = _decisions(a), _decisions(b)
    sa, sb = a.get("selection"), b.get("selection")
    pa, pb = a.get("plausibility"), b.get("plausibility")
    notes = []
    rows = []
    for i in sorted(set(da) | set(db)):
        xa, xb = da.get(i), db.get(i)
        ca = sa.cost(i) if sa is not None else None
        cb = sb.cost(i) if sb is not None else None
        names = list(dict.fromkeys(list(ca.per_constraint if ca else []) + list(cb.per_constraint if cb else [])))
        per = {n: (None if ca is None else ca.per_constraint.get(n), None if cb is None else cb.per_constraint.get(n))
               for n in names}
        sva = float(pa.plausibility.s_vis[i]) if pa is not None and i < len(pa.plausibility.s_vis) else None
        svb = float(pb.plausibility.s_vis[i]) if pb is not None and i < len(pb.plausibility.s_vis) else None
        rows.append(RolloutChange(i, (getattr(xa, "status", None), getattr(xb, "status", None)),
                                  (getattr(xa, "reason", None), getattr(xb, "reason", None)),
                                  (None if ca is None else float(ca.total), None if cb is None else float(cb.total)),
                                  (sva, svb), per))
    trajs = []
    for name, get in (("xi0", lambda st: st.get("retarget")),
                      ("xi*", lambda st: st.get("optimize").trajectory if st.get("optimize") is not None else None)):
        ta, tb = get(a), get(b)
        if ta is None or tb is None:
            notes.append(f"{name}: only in {'A' if tb is None and ta is not None else 'B' if tb is not None else 'neither'}")
            continue
        try:
            trajs.append(trajectory_distance(name, ta.T_world_ee, tb.T_world_ee))
        except DiffError as e:
            notes.append(str(e))
    va, vb = verdict_of(a), verdict_of(b)
    known = set(a.loaded) & set(b.loaded)
    differ = [s for s in STAGES if s in known and (a.fingerprints.get(s), a.backends.get(s), a.versions.get(s) is None)
              != (b.fingerprints.get(s), b.backends.get(s), b.versions.get(s) is None)]
    prog_a, prog_b = a.get("constraints"), b.get("constraints")
    na = set(prog_a.names) if prog_a is not None else set()
    nb = set(prog_b.names) if prog_b is not None else set()
    return TrialDiff(
        a=a.label, b=b.label, task=a.task,
        accepted=(sa.selection.accepted if sa else None, sb.selection.accepted if sb else None),
        eps=(sa.selection.eps if sa else None, sb.selection.eps if sb else None),
        rollouts=tuple(rows), trajectories=tuple(trajs),
        verdicts=(None if va is None else va.reason, None if vb is None else vb.reason),
        success=(None if va is None else bool(va.success), None if vb is None else bool(vb.success)),
        stages_differ=tuple(differ), constraints_only_in=(tuple(sorted(na - nb)), tuple(sorted(nb - na))),
        notes=tuple(notes))


def _num(x: float | None) -> str:
    if x is None:
        return "-"
    return "inf" if not math.isfinite(x) else f"{x:.4g}"


def _delta(a: float | None, b: float | None) -> str:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
        return ""
    return f" ({b - a:+.3g})"


def format_diff(d: TrialDiff, all_rollouts: bool = False) -> str:
    """The diff for people: the decisions that changed first, then costs, s_vis, trajectories, verdicts."""
    lines = [f"A = {d.a}", f"B = {d.b}", f"task {d.task}: accepted {d.accepted[0]} -> {d.accepted[1]}; "
             f"eps {_num(d.eps[0])} -> {_num(d.eps[1])}"]
    lines.append("stages run with other inputs or backends: " + (", ".join(d.stages_differ) or "none"))
    if any(d.constraints_only_in):
        lines.append(f"constraints only in A: {', '.join(d.constraints_only_in[0]) or '-'}; "
                     f"only in B: {', '.join(d.constraints_only_in[1]) or '-'}")
    lines.append("")
    lines.append("| rollout | A | B | cost A | cost B | s_vis A | s_vis B |")
    lines.append("|---|---|---|---|---|---|---|")
    for r in d.rollouts:
        if not (all_rollouts or r.decision_changed or r.cost[0] != r.cost[1]):
            continue
        mark = " **changed**" if r.decision_changed else ""
        lines.append(f"| {r.rollout}{mark} | {r.status[0] or '-'} | {r.status[1] or '-'} | {_num(r.cost[0])} | "
                     f"{_num(r.cost[1])}{_delta(*r.cost)} | {_num(r.s_vis[0])} | {_num(r.s_vis[1])}{_delta(*r.s_vis)} |")
    for r in d.flipped:
        lines.append(f"\nrollout {r.rollout}: {r.status[0]} -> {r.status[1]}")
        lines.append(f"  A: {r.reason[0]}")
        lines.append(f"  B: {r.reason[1]}")
        moved = [(n, a, b) for n, (a, b) in r.per_constraint.items() if a != b]
        for n, a, b in sorted(moved, key=lambda x: -abs((x[2] or 0) - (x[1] or 0)) if all(
                v is not None and math.isfinite(v) for v in x[1:]) else 0):
            lines.append(f"  {n}: {_num(a)} -> {_num(b)}{_delta(a, b)}")
    lines.append("")
    for t in d.trajectories:
        lines.append(f"{t.name}: position max {t.position_max_m * 100:.2f} cm, mean {t.position_mean_m * 100:.2f} cm; "
                     f"rotation max {t.rotation_max_deg:.2f} deg, mean {t.rotation_mean_deg:.2f} deg")
    for n in d.notes:
        lines.append(f"note: {n}")
    lines.append(f"verdict A: {d.verdicts[0] or 'not executed'}")
    lines.append(f"verdict B: {d.verdicts[1] or 'not executed'}")
    return "\n".join(lines)
