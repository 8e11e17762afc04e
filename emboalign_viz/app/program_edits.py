"""Live edits of the constraint program, eps and lambda: what "Apply" does, off the callback thread.

An edit is a `ProgramEdit` (new source, the constraints switched off, eps, lambda, lift_all). `apply_edit` runs
on the app's worker thread: it stores the program as a new version (none is overwritten; the session
saves every version), changes the config, re-runs selection (the costs of every lifted rollout, then
Eq. 5) and then everything downstream that had run before, and returns an `EditResult` saying what
changed (a rollout newly accepted or rejected). Edits from several browsers queue and apply in order:
each is a version of its own, the last one applied is the active one.

The on/off toggle is a per-constraint `ConstraintSpec.enabled` flag stored with the version (the
same source with a constraint switched off is a new version; `scope_mask` gives it no timesteps,
so it costs nothing, but its values are still evaluated and plotted).
"""

from __future__ import annotations

import difflib
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from pipeline.core.geometry import invert_pose, make_pose, rotvec_to_matrix, transform_points
from pipeline.core.types import STAGES, ConstraintProgram, Trajectory
from pipeline.selection.spatial import grasped_mask

# Stages an edit re-runs, in order, if they had run before the edit (selection always, if it had).
DOWNSTREAM = ("selection", "grasp", "retarget", "optimize", "execute")


@dataclass(frozen=True)
class ProgramEdit:
    """What one "Apply" asks for; None leaves that part as it is."""

    source: str | None = None
    disabled: frozenset[str] | None = None  # constraint names switched off in the new version
    eps: float | None = None
    lam: float | None = None
    lift_all: bool | None = None  # lift (and cost) every rollout, not only up to the accepted one
    client_id: int | None = None  # who applied it (notifications say "from another browser")
    submitted: float = field(default_factory=time.perf_counter)


@dataclass(frozen=True)
class EditResult:
    """What an applied edit did."""

    edit: ProgramEdit
    version: int | None  # the program version now active (None if the edit made none)
    previous_version: int | None
    new_program: bool  # a new program version was stored
    config_changes: dict[str, tuple[float, float]]  # field -> (before, after); lift_all as bools
    accepted_before: int | None
    accepted_after: int | None
    newly_accepted: tuple[int, ...]
    newly_rejected: tuple[int, ...]
    status_before: dict[int, str]
    status_after: dict[int, str]
    cost_before: dict[int, float]  # total cost of every lifted rollout before the edit
    reran: tuple[str, ...]  # stages run again, in order
    recomputed: bool  # False: the program has no usable constraint, downstream left stale
    error: str | None = None  # a config value refused, or the program's own error
    constraint_errors: dict[str, str] = field(default_factory=dict)
    costs_pushed_s: float | None = None  # from submit to the selection's output being pushed
    duration_s: float = 0.0

    def summary(self) -> str:
        """One line for a notification."""
        parts = []
        if self.new_program:
            parts.append(f"program v{self.version} active")
        for k, (a, b) in self.config_changes.items():
            parts.append(f"{k} {a} → {b}" if isinstance(a, bool) else f"{k} {a:.4g} → {b:.4g}")
        if self.newly_accepted:
            parts.append("newly accepted: " + ", ".join(f"rollout {i}" for i in self.newly_accepted))
        if self.newly_rejected:
            parts.append("newly rejected: " + ", ".join(f"rollout {i}" for i in self.newly_rejected))
        if self.recomputed and not (self.newly_accepted or self.newly_rejected) and "selection" in self.reran:
            parts.append("no decision changed")
        if self.error:
            parts.append(f"error: {self.error}")
        if self.constraint_errors:
            parts.append(f"{len(self.constraint_errors)} constraint(s) with errors")
        return "; ".join(parts) or "nothing changed"


def _statuses(trial) -> tuple[int | None, dict[int, str], dict[int, float]]:
    sel = trial.outputs.get("selection") if trial.state("selection") in ("done", "reused") else None
    if sel is None:
        return None, {}, {}
    return (sel.selection.accepted, {d.rollout: d.status for d in sel.selection.decisions},
            {c.rollout: float(c.total) for c in sel.costs})


def with_disabled(program: ConstraintProgram, disabled: frozenset[str]) -> ConstraintProgram:
    """The same program with the named constraints switched off (every other one on)."""
    return replace(program, constraints=tuple(replace(c, enabled=c.name not in disabled)
                                              for c in program.constraints))


def store_program(trial, source: str, disabled: frozenset[str] = frozenset()) -> ConstraintProgram:
    """`trial.set_program(source)` with the per-constraint enabled flags set before the session saves it."""
    forward = trial.on_record

    def record(rec, output):
        if rec.stage == "constraints" and output is not None and disabled:
            output = with_disabled(output, disabled)
            trial.programs[-1] = output
            trial.outputs["constraints"] = output
        if forward is not None:
            forward(rec, output)

    trial.on_record = record
    try:
        prog = trial.set_program(source, origin="edit", backend="user")
    finally:
        trial.on_record = forward
    if disabled and trial.program is prog:  # no session: nothing was recorded
        prog = with_disabled(prog, disabled)
        trial.programs[-1] = prog
        trial.outputs["constraints"] = prog
    return trial.program


def usable(program: ConstraintProgram | None) -> bool:
    """Whether the program has at least one constraint that compiled."""
    return program is not None and any(c.error is None for c in program.constraints)


def apply_edit(trial, edit: ProgramEdit, run_stage: Callable[[str], Any],
               on_costs: Callable[[], None] | None = None) -> EditResult:
    """Apply one edit to `trial` (on the worker thread); see the module docstring.

    Args:
        trial: the `pipeline.graph.trial.Trial`.
        edit: what to change.
        run_stage: runs one stage and tells the panels (the app's `AppState._run_one`).
        on_costs: called right after selection ran (the new costs are on their way to the browsers).
    """
    t0 = time.perf_counter()
    before_states = {s: trial.state(s) for s in STAGES}
    had_run = {s for s, st in before_states.items() if st != "not-run"}
    acc0, stat0, cost0 = _statuses(trial)
    prev = trial.program
    prev_version = prev.version if prev is not None else None
    error = None
    config_changes: dict[str, tuple[float, float]] = {}
    changes: dict[str, float] = {}
    if edit.eps is not None and float(edit.eps) != float(trial.config.eps):
        changes["eps"] = float(edit.eps)
    if edit.lam is not None and float(edit.lam) != float(trial.config.optimize.lam):
        changes["lam"] = float(edit.lam)
    if edit.lift_all is not None and bool(edit.lift_all) != bool(trial.config.lift_all):
        changes["lift_all"] = bool(edit.lift_all)
    if changes:
        old = {"eps": float(trial.config.eps), "lam": float(trial.config.optimize.lam),
               "lift_all": bool(trial.config.lift_all)}
        try:
            trial.set_config(**changes)
            config_changes = {k: (old[k], v) for k, v in changes.items()}
        except ValueError as e:
            error = str(e)
    new_program = False
    source = edit.source
    disabled = edit.disabled
    if prev is not None or source is not None:
        cur_source = prev.source if prev is not None else None
        cur_disabled = frozenset(c.name for c in prev.constraints if not c.enabled) if prev is not None else frozenset()
        src = source if source is not None else cur_source
        dis = disabled if disabled is not None else cur_disabled
        if src is not None and (src != cur_source or dis != cur_disabled):
            store_program(trial, src, frozenset(dis))
            new_program = True
    prog = trial.program
    cerrors = {c.name: c.error for c in prog.constraints if c.error} if prog is not None else {}
    if prog is not None and prog.program_error:
        error = (error + "; " if error else "") + prog.program_error
    recomputed = usable(prog)
    reran: list[str] = []
    pushed = None
    if recomputed:
        for s in DOWNSTREAM:
            if s not in had_run or trial.state(s) in ("done", "reused"):
                continue  # never ran (the user has not got that far), or the edit did not touch it
            rec = run_stage(s)
            reran.append(s)
            if s == "selection":
                pushed = time.perf_counter() - edit.submitted
                if on_costs is not None:
                    on_costs()
            if rec.state in ("failed", "cancelled"):
                break
    acc1, stat1, _ = _statuses(trial)
    newly_acc = tuple(sorted(i for i, st in stat1.items() if st == "accepted" and stat0.get(i) != "accepted"))
    newly_rej = tuple(sorted(i for i, st in stat1.items()
                             if st == "rejected" and stat0.get(i) in ("accepted", "fallback")))
    return EditResult(
        edit=edit, version=prog.version if prog is not None else None, previous_version=prev_version,
        new_program=new_program, config_changes=config_changes, accepted_before=acc0, accepted_after=acc1,
        newly_accepted=newly_acc, newly_rejected=newly_rej, status_before=stat0, status_after=stat1,
        cost_before=cost0,
        reran=tuple(reran), recomputed=recomputed, error=error, constraint_errors=cerrors,
        costs_pushed_s=pushed, duration_s=time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------
# Diffs and versions
# ----------------------------------------------------------------------------------------------


def unified_diff(old: str, new: str, old_name: str, new_name: str) -> str:
    """difflib's unified diff of two sources ('' when equal)."""
    lines = difflib.unified_diff(old.splitlines(keepends=True), new.splitlines(keepends=True),
                                 fromfile=old_name, tofile=new_name)
    return "".join(line if line.endswith("\n") else line + "\n" for line in lines)


def diff_markdown(old: ConstraintProgram | None, new: ConstraintProgram | None, what: str) -> str:
    """The diff as a markdown code block, with a line saying what is compared."""
    if old is None or new is None:
        return f"_no {what} to compare with_"
    text = unified_diff(old.source, new.source, f"v{old.version} ({old.origin})", f"v{new.version} ({new.origin})")
    flags_old = {c.name for c in old.constraints if not c.enabled}
    flags_new = {c.name for c in new.constraints if not c.enabled}
    notes = []
    if flags_old != flags_new:
        on = sorted(flags_old - flags_new)
        off = sorted(flags_new - flags_old)
        if off:
            notes.append("switched off: " + ", ".join(f"`{n}`" for n in off))
        if on:
            notes.append("switched on: " + ", ".join(f"`{n}`" for n in on))
    head = f"**v{new.version} vs {what} v{old.version}**" + (f" ({'; '.join(notes)})" if notes else "")
    if not text:
        return head + "\n\n_the sources are identical_"
    return head + "\n\n```diff\n" + text.replace("```", "`\u200b``") + "```"


def parent_program(programs: list[ConstraintProgram], program: ConstraintProgram | None) -> ConstraintProgram | None:
    """The version `program` was edited from (its parent), else the one before it."""
    if program is None:
        return None
    by_version = {p.version: p for p in programs}
    if program.parent_version is not None and program.parent_version in by_version:
        return by_version[program.parent_version]
    older = [p for p in programs if p.version < program.version]
    return older[-1] if older else None


def original_program(programs: list[ConstraintProgram]) -> ConstraintProgram | None:
    """The VLM's program: the first version with origin "vlm" (else the first version)."""
    for p in programs:
        if p.origin == "vlm":
            return p
    return programs[0] if programs else None


# ----------------------------------------------------------------------------------------------
# Constraint values along a trajectory (xi0, xi*, an optimizer iterate)
# ----------------------------------------------------------------------------------------------


def trajectory_inputs(T_world_ee: np.ndarray, keypoints_xyz: np.ndarray, grasped: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(ee (T,3), keypoints (T,K,3)) along a gripper trajectory, as the optimizer evaluates them.

    The grasped object's keypoints are fixed in the gripper frame at t = 0 (the grasp) and follow the
    gripper; every other keypoint stays where the observation put them.
    """
    T = np.asarray(T_world_ee, dtype=np.float64)
    kp = np.asarray(keypoints_xyz, dtype=np.float64)
    g = np.asarray(grasped, dtype=bool)
    ee = T[:, :3, 3].copy()
    kps = np.broadcast_to(kp, (T.shape[0],) + kp.shape).copy()
    if g.any():
        k_ee = transform_points(invert_pose(T[0]), kp[g])
        kps[:, g] = np.einsum("tij,gj->tgi", T[:, :3, :3], k_ee) + ee[:, None, :]
    return ee, kps


def iterate_poses(xi0: Trajectory, iterate: np.ndarray) -> np.ndarray:
    """(T,4,4) gripper poses of one optimizer iterate (T,6) = (p_t, r_t), r_t relative to xi0_t."""
    it = np.asarray(iterate, dtype=np.float64)
    R0 = np.asarray(xi0.T_world_ee)[:, :3, :3]
    return make_pose(rotvec_to_matrix(it[:, 3:]) @ R0, it[:, :3])


def trajectory_values(trial, T_world_ee: np.ndarray) -> tuple[np.ndarray, dict[str, str]]:
    """(T, C) raw values of every constraint of the current program along a trajectory, and errors."""
    prog = trial.program
    kp = trial.outputs.get("keypoints")
    if prog is None or kp is None:
        raise ValueError("no program or keypoints")
    grasped = grasped_mask(prog, kp.instance_ids)
    ee, kps = trajectory_inputs(T_world_ee, kp.xyz, grasped)
    res = trial.sandbox.evaluate(prog, ee, kps, grasped)
    return np.asarray(res.values, dtype=np.float64), dict(res.errors)
