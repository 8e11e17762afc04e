"""Headless runs: a Trial wired to a session on disk and a Rerun recording.

`run_headless` is what `emboalign-viz run` calls, and what tests call directly.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from emboalign_viz.app.restore import scene_name
from emboalign_viz.progress import TerminalProgress
from emboalign_viz.store import SessionStore
from pipeline.constraints import export_rekep, import_rekep, parse_program
from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import STAGES
from pipeline.execute import is_judged, verdict_word
from pipeline.graph import StageRecord, Trial
from pipeline.graph.backends import apply_choice
from pipeline.graph.edits import program_failure


def resolve_store(store: Path | None) -> Path:
    """--store, else $EMBOALIGN_SESSIONS, else ./sessions."""
    if store is not None:
        return Path(store)
    env = os.environ.get("EMBOALIGN_SESSIONS")
    return Path(env) if env else Path.cwd() / "sessions"


def config_from_args(args) -> PipelineConfig:
    """The PipelineConfig an argparse namespace of `run` asks for (validated)."""
    cfg = PipelineConfig(task=args.task or "stack", seed=0 if args.seed is None else args.seed)
    changes: dict[str, Any] = {}
    if args.n is not None:
        changes["n_rollouts"] = args.n
    if args.frames is not None:
        changes["n_frames"] = args.frames
    if args.eps is not None:
        changes["eps"] = args.eps
    if args.fallback is not None:
        changes["fallback"] = args.fallback
    if args.lift_all:
        changes["lift_all"] = True
    if args.use_diagnostics:
        changes["use_diagnostics"] = True
    if args.scope is not None:
        changes["scope_mode"] = args.scope
    cfg = replace(cfg, **changes)
    if args.lam is not None:
        cfg = replace(cfg, optimize=replace(cfg.optimize, lam=args.lam))
    cfg.validate()
    return cfg


def load_program_file(path: Path) -> tuple[str, dict | None]:
    """A .py program, or a ReKep folder (stage files + metadata.json)."""
    path = Path(path)
    if path.is_dir():
        return import_rekep(path)
    try:
        return path.read_text(), None
    except OSError as e:
        raise ValueError(f"{path}: cannot read the constraint program ({e.strerror})") from None


def load_usable_program(path: Path) -> tuple[str, dict | None]:
    """`load_program_file`, then refuse a program that cannot be used at all before any session is made.

    Raises:
        ValueError: the file cannot be read, or no constraint of it compiles (its line and message).
    """
    source, meta = load_program_file(path)
    failure = program_failure(parse_program(source, origin="import", backend="user", metadata=meta))
    if failure is not None:
        raise ValueError(f"{path}: the constraint program cannot be used: {failure}; no session was made")
    return source, meta


def export_program_rekep(program_path: Path, folder: Path) -> None:
    """Write the program at `program_path` (a .py file or a ReKep folder) as a ReKep folder."""
    source, meta = load_program_file(program_path)
    prog = parse_program(source, origin="import", backend="user", metadata=meta)
    export_rekep(prog, meta or {}, folder)


class SessionRecorder:
    """Stores every stage output in the session and logs it to Rerun, as the trial runs."""

    def __init__(self, trial: Trial, session, rec=None, progress: TerminalProgress | None = None, *,
                 open_rec: Callable[[], Any] | None = None) -> None:
        self.trial = trial
        self.session = session
        self.rec = rec
        self.progress = progress
        self._open_rec = open_rec  # opens the recording once the session's folder is final (its first record)
        self._saved_counts: dict[str, int] = {}

    def __call__(self, record: StageRecord, output: Any) -> None:
        s = self.session
        common = dict(backend=record.backend, params=record.params, duration_s=record.duration_s,
                      inputs=record.fingerprint, note=record.note)
        if record.state == "done":
            if record.stage == "constraints":
                common["origin"] = "edit" if output.origin == "edit" else (
                    "import" if output.origin == "import" else "run")
            if record.stage == "keypoints" and record.backend == "user":
                common["origin"] = "edit"
            s.save_output(record.stage, output, **common)
            if self.rec is None and self._open_rec is not None:
                self.rec, self._open_rec = self._open_rec(), None
            self._log(record.stage, output)
            if record.stage == "constraints" and output.origin == "vlm":
                self._save_vlm_exchange(record.version)
            if record.stage == "selection":
                self._resave_on_demand()
        elif record.state == "failed":
            s.save_output(record.stage, None, state="failed", error=record.error, **common)
        elif record.state in ("skipped", "cancelled", "needs-input"):
            word = "needs input" if record.state == "needs-input" else record.state
            s.save_output(record.stage, None, state="not-run", note=f"{word}: {record.note}",
                          **{k: v for k, v in common.items() if k != "note"})
        if self.progress is not None and record.state != "running":
            extra = f" ({record.note})" if record.note else ""
            err = f": {record.error}" if record.error else ""
            self.progress.end(f"  {record.stage:<13} {record.state:<8} {record.duration_s:6.2f}s "
                              f"{record.backend}{err}{extra}"[:200])
        if record.stage in ("tracking", "depth") and output is not None:
            self._saved_counts[record.stage] = len(output.tracks)

    def _save_vlm_exchange(self, version: int) -> None:
        """A VLM-written program: keep what was asked and answered beside it (vlm/vN/)."""
        meta = self.trial.vlm_metadata
        if not any(k in meta for k in ("prompt", "raw_answer")):
            return  # the embedded recorded program: nothing was asked
        folder = f"vlm/v{version}"
        if meta.get("prompt") is not None:
            self.session.save_text(f"{folder}/prompt.txt", str(meta["prompt"]))
        if meta.get("raw_answer") is not None:
            self.session.save_text(f"{folder}/raw_answer.txt", str(meta["raw_answer"]))
        rest = {k: v for k, v in meta.items() if k not in ("prompt", "raw_answer")}
        self.session.save_json(f"{folder}/exchange.json", json.loads(json.dumps(rest, default=str)))

    def _resave_on_demand(self) -> None:
        """Selection lifted more rollouts: store the grown tracking and depth outputs too."""
        for stage in ("tracking", "depth"):
            out = self.trial.outputs.get(stage)
            if out is not None and len(out.tracks) > self._saved_counts.get(stage, 0):
                rec = self.trial.records[stage]
                self.session.save_output(stage, out, backend=rec.backend, params=rec.params,
                                         inputs=rec.fingerprint, note=rec.note)
                self._saved_counts[stage] = len(out.tracks)
                self._log(stage, out)

    def _log(self, stage: str, output: Any) -> None:
        if self.rec is None:
            return
        from emboalign_viz import rerun_log as rl  # heavy: rerun loads only when a recording is written

        t = self.trial
        if stage == "observation":
            rl.log_observation(self.rec, output)
        elif stage == "keypoints":
            rl.log_keypoints(self.rec, output)
        elif stage == "rollouts":
            rl.log_rollouts(self.rec, output)
        elif stage == "plausibility":
            rl.log_rollouts_scores(self.rec, output.plausibility)
        elif stage == "depth":
            for tr3 in output.tracks:
                tr2 = t.outputs["tracking"].get(tr3.rollout)
                rl.log_tracks(self.rec, tr2, tr3)
        elif stage == "selection":
            for cost in output.costs:
                rl.log_costs(self.rec, cost, t.program.names)
            rl.log_selection(self.rec, output.selection)
        elif stage == "grasp":
            rl.log_grasp(self.rec, output)
        elif stage == "retarget":
            rl.log_trajectory(self.rec, "xi0", output)
        elif stage == "optimize":
            rl.log_trajectory(self.rec, "xi_opt", output.trajectory)
            rl.log_opt_trace(self.rec, output.trace)
        elif stage == "execute":
            rl.log_verdict(self.rec, output.verdict)


def summarize(trial: Trial, session=None, wall_s: float | None = None) -> dict[str, Any]:
    """What a headless run reports (and what --json prints)."""
    scene = None
    if getattr(trial, "imported", False) and session is not None:
        scene = scene_name(session)
    sel = trial.outputs.get("selection")
    rejected = []
    accepted = None
    diagnostics = {}
    scores = trial.outputs.get("plausibility")
    if scores is not None:
        diagnostics = {d.rollout: {"first_frame_error": round(float(d.first_frame_error), 4),
                                   "camera_motion_max_px": round(float(d.camera_motion_max_px), 2)}
                       for d in scores.diagnostics}
    if sel is not None and trial.state("selection") in ("done", "reused"):
        accepted = sel.selection.accepted
        rejected = [{"index": d.rollout, "status": d.status, "reason": d.reason}
                    for d in sel.selection.decisions if d.status != "accepted"]
    cost_init = cost_opt = obj_init = obj_opt = None
    opt = trial.outputs.get("optimize")
    if opt is not None and trial.state("optimize") in ("done", "reused"):
        cc = opt.trace.constraint_costs
        cost_init, cost_opt = float(np.sum(cc[0])), float(np.sum(cc[-1]))
        obj_init, obj_opt = float(opt.trace.objective[0]), float(opt.trace.objective[-1])
    ex = trial.outputs.get("execute")
    success = None
    verdict_reason = verdict_source = verdict_text = ""
    plan = None
    if ex is not None and trial.state("execute") in ("done", "reused"):
        v = ex.verdict
        success = bool(v.success) if is_judged(v) else None  # a plan-only verdict does not judge the task
        verdict_reason, verdict_source, verdict_text = v.reason, v.source, verdict_word(v)
        if "preflight" in v.details:
            plan = {"ok": bool(v.details.get("plan_ok")), "checks": v.details["preflight"]}
    stages = {}
    for s in STAGES:
        r = trial.records.get(s)
        stages[s] = None if r is None else {
            "state": trial.state(s), "backend": r.backend, "duration_s": round(r.duration_s, 4),
            "note": r.note, "error": r.error}
    return {
        "session": None if session is None else str(session.path),
        "task": None if getattr(trial, "imported", False) else trial.config.task,
        "seed": trial.config.seed,
        "scene": scene,
        "instruction": trial.outputs["observation"].instruction if "observation" in trial.outputs else "",
        "accepted": accepted,
        "rejected": rejected,
        "eps": trial.config.eps,
        "cost_init": cost_init,
        "cost_opt": cost_opt,
        "objective_init": obj_init,
        "objective_opt": obj_opt,
        "success": success,
        "verdict": verdict_reason,
        "verdict_source": verdict_source,
        "verdict_word": verdict_text,
        "preflight": plan,
        "backends": {s: v["backend"] for s, v in stages.items() if v is not None and v["backend"]},
        "diagnostics": diagnostics,  # beyond the paper; used for selection only with --use-diagnostics
        "stages": stages,
        "wall_s": None if wall_s is None else round(wall_s, 3),
    }


def format_summary(summary: dict[str, Any]) -> str:
    """The human-readable end of `emboalign-viz run`."""
    where = (f"scene     {summary['scene']} (imported)" if summary.get("task") is None
             else f"task      {summary['task']} (seed {summary['seed']})")
    lines = ["", f"session   {summary['session']}", f"{where}: {summary['instruction']}"]
    acc = summary["accepted"]
    lines.append(f"accepted  {'none' if acc is None else f'rollout {acc}'} (eps = {summary['eps']:g})")
    diag = summary.get("diagnostics", {})

    def d_text(i: int) -> str:
        d = diag.get(i)
        return "" if d is None else (f" [first-frame {d['first_frame_error']:.3f}, "
                                     f"camera motion {d['camera_motion_max_px']:.1f} px]")

    if acc is not None:
        lines.append(f"  rollout {acc:2d} accepted  {d_text(acc).strip()}")
    for r in summary["rejected"]:
        lines.append(f"  rollout {r['index']:2d} {r['status']:<10} {r['reason']}{d_text(r['index'])}")
    if summary["cost_init"] is not None:
        lines.append(f"cost      constraints {summary['cost_init']:.4g} -> {summary['cost_opt']:.4g} "
                     f"(objective {summary['objective_init']:.4g} -> {summary['objective_opt']:.4g})")
    else:
        lines.append("cost      optimization did not run")
    word = summary.get("verdict_word") or "not executed"
    source = f" ({summary['verdict_source']})" if summary.get("verdict_source") else ""
    lines.append(f"verdict   {word}{source}{': ' + summary['verdict'] if summary['verdict'] else ''}")
    for c in (summary.get("preflight") or {}).get("checks", []):
        if not c["ok"]:
            lines.append(f"  pre-flight {c['name']}: {c['detail']}")
    for s, st in summary.get("stages", {}).items():
        if st is not None and st["state"] == "needs-input":
            lines.append(f"needs     {s}: {st['note']}")
        if st is not None and st["state"] == "failed":
            lines.append(f"failed    {s}: {st['error']}")
    lines.append("backends  " + ", ".join(f"{k}={v}" for k, v in summary["backends"].items()))
    if summary.get("wall_s") is not None:
        lines.append(f"wall      {summary['wall_s']:.1f} s")
    return "\n".join(lines)


def open_recording(session):
    """One explicit Rerun stream per session, writing recording.rrd."""
    from emboalign_viz import rerun_log  # heavy: rerun loads only when a recording is written

    return rerun_log.open_recording(session.path / "recording.rrd", session.session_id)


def run_headless(
    config: PipelineConfig,
    *,
    store: Path | None = None,
    program: Path | None = None,
    rerun: bool = True,
    tags: tuple[str, ...] = (),
    quiet_progress: bool = True,
    trial_hook=None,
    backends=None,
) -> dict[str, Any]:
    """Run every stage on the embedded tabletop, store the session, return the summary.

    A `program` that cannot be read, or of which no constraint compiles (`load_usable_program`), is
    refused with a ValueError before any session is made: `emboalign-viz run` exits 2 with the file, the
    line and the parser's message. The session is a draft, never listed, until its first stage record.

    Args:
        config: the trial's parameters (validated).
        store: session store root (see `resolve_store`).
        program: a constraint program file or ReKep folder to use instead of the embedded VLM's.
        rerun: write recording.rrd.
        tags: session tags, e.g. ("benchmark",).
        quiet_progress: no progress on stderr.
        trial_hook: called with the Trial after the run and before it closes (benchmarks use it).
        backends: a `pipeline.graph.backends.BackendChoice` (None: the embedded backends); stored in the session.
    """
    from pipeline.sim import make_world  # heavy: pipeline.sim loads open3d

    config.validate()
    t0 = time.perf_counter()
    store_obj = SessionStore(resolve_store(store))
    store_obj.ensure_writable()
    # Everything that can refuse the run does so before the session exists; the session itself is a
    # draft (hidden, never listed) until its first stage record is written, and is removed if the run
    # stops before that.
    loaded = load_usable_program(program) if program is not None else None
    world = make_world(config.task, config.seed, config.width, config.height)
    session = store_obj.create(config, world.instruction, tags=tags, task=config.task, draft=True)
    progress = TerminalProgress(quiet=quiet_progress)
    trial = Trial(config, world=world)
    result: dict[str, Any]
    recorder = None
    try:
        session.save_eval_only("world", world.to_dict())
        if backends is not None and not backends.is_embedded:
            apply_choice(trial, backends)
            session.set_backends(backends.to_dict())
        recorder = SessionRecorder(trial, session, None, None if quiet_progress else progress,
                                   open_rec=(lambda: open_recording(session)) if rerun else None)
        trial.on_record = recorder
        if loaded is not None:
            source, meta = loaded
            trial.set_program(source, origin="import", backend=f"file:{Path(program).name}", metadata=meta)
        for stage in STAGES:
            progress.begin(stage)
            trial.run_stage(stage, StageContext(on_progress=progress))
            if stage == "rollouts" and trial.sim_private is not None:
                session.save_eval_only("sim_private", trial.sim_private.to_dict())
        ex = trial.outputs.get("execute")
        if ex is not None and trial.state("execute") == "done" and is_judged(ex.verdict):
            session.add_verdict(ex.verdict)
        if trial_hook is not None:
            trial_hook(trial, session)
        if recorder.rec is not None:
            from emboalign_viz import rerun_log  # heavy: rerun loads only when a recording is written

            rerun_log.close_recording(recorder.rec)
            session.set_recording()
        result = summarize(trial, session, time.perf_counter() - t0)
    except BaseException:
        session.discard_draft()  # a start that wrote no stage leaves no session behind
        raise
    finally:
        trial.close()
    return result
