"""`bench triage`: embedded trials with one known cause of failure injected each, and how often the
triage names it.

A base trial is a (task, seed) of the evaluation seeds whose clean run succeeds, so that the injected
cause is the only one. Bases are taken seed by seed over the tasks, in order, until there are enough;
the ones whose clean run fails are listed and skipped. Each base gives five trials, all reusing its
rendered rollouts and their plausibility scores (nothing else is shared):

- `defect`: one defective rollout (the simulator's labels pick it) forced through selection: it is
  ranked most plausible and eps is raised to its cost, as if the world model and the constraints had
  both missed it; expected "video generation quality";
- `referring`: one constraint of the last stage (the goal) reads a keypoint of another object where it
  read one of the grasped object's (the program rewritten through its AST); expected "VLM keypoint
  referring";
- `depth`: the rollouts' depth warped radially (a bowl, 10% at the image corners) and its scale
  creeping by 12% over the rollout, which no single scale and shift can undo; expected "depth
  estimation";
- `grasp`: the grasp moved along its closing axis until its centre is 1.5 cm past the far side of what
  its fingers closed on, before retargeting; expected "retargeting failure";
- `clean`: the base itself; expected no failure.

A trial whose injected cause did not make it fail has no failure to triage: it is left out of the
confusion matrix and the agreement (and counted, as `injected_but_succeeded`; `agreement_all` counts
it as a miss). The triage sees each trial's stage outputs only (as `StoredTrial`); the simulator's
truth is used here to build the causes and to score, never by the triage.
"""

from __future__ import annotations

import ast
import inspect
import time
from dataclasses import replace
from typing import Any

import numpy as np

from emboalign_viz.progress import TerminalProgress
from emboalign_viz.review.live import stored_from_trial
from emboalign_viz.review.signals import grasp_hold, grasped_surface, program_refs
from emboalign_viz.review.triage import MODES, triage
from pipeline.core.config import TASKS, PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import STAGES, Scores

CAUSES = ("defect", "referring", "depth", "grasp", "clean")
EXPECTED: dict[str, str | None] = {"defect": "video-generation-quality", "referring": "vlm-keypoint-referring",
                                   "depth": "depth-estimation", "grasp": "retargeting-failure", "clean": None}
SHARED = ("observation", "keypoints", "constraints", "rollouts", "plausibility")
GRASP_SHIFT_M = 0.035
WARP_CORNER = 0.10
SCALE_DRIFT = 0.12
GRASP_BEYOND_M = 0.015


class RadialWarpDepth:
    """A depth backend wrapper beyond any affine map: every frame bent into a bowl (a at the image corners)
    and its scale creeping by `drift` from the first frame to the last."""

    def __init__(self, inner, a: float = WARP_CORNER, drift: float = SCALE_DRIFT) -> None:
        self.inner, self.a, self.drift = inner, a, drift
        self.name = inner.name  # the triage must not learn the cause from a name

    def estimate(self, rollout, ctx=None, **kw):
        if "reference_depth" in inspect.signature(self.inner.estimate).parameters:
            d = self.inner.estimate(rollout, ctx, **kw)
        else:
            d = self.inner.estimate(rollout, ctx)
        T, H, W = d.shape
        yy, xx = np.mgrid[0:H, 0:W]
        r2 = ((xx - (W - 1) / 2) / ((W - 1) / 2)) ** 2 + ((yy - (H - 1) / 2) / ((H - 1) / 2)) ** 2
        drift = 1.0 + self.drift * np.linspace(0.0, 1.0, T)[:, None, None]  # the scale creeps over time
        return (d * (1.0 + self.a * r2 / 2.0)[None] * drift).astype(d.dtype)


def wrong_keypoint_program(source: str, program, keypoints, instance_names, rng) -> tuple[str, str, int, int] | None:
    """The program with one constraint reading keypoint k' of another object where it read the grasped
    object's keypoint k; (source, constraint, k, k') or None when no constraint reads the grasped object."""
    g = program.grasp_keypoint
    if g is None:
        return None
    ids = np.asarray(keypoints.instance_ids)
    grasped = set(np.flatnonzero(ids == ids[g]).tolist())
    refs = [r for r in program_refs(program, keypoints, instance_names) if grasped & set(r.reads)]
    if not refs:
        return None
    stage = {c.name: c.stage for c in program.constraints}
    last = max(stage[r.constraint] for r in refs)
    refs = [r for r in refs if stage[r.constraint] == last]  # the goal: a wrong keypoint there matters
    ref = refs[int(rng.integers(len(refs)))]
    k = sorted(grasped & set(ref.reads))[int(rng.integers(len(grasped & set(ref.reads))))]
    others = np.flatnonzero(ids != ids[g])
    k2 = int(others[int(rng.integers(others.size))])
    tree = ast.parse(source)
    for fn in tree.body:
        if not (isinstance(fn, ast.FunctionDef) and fn.name == ref.constraint):
            continue
        for node in ast.walk(fn):
            spots = []
            if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) and node.value.id == "keypoints":
                spots = [node.slice]
            elif isinstance(node, ast.Call) and any(isinstance(a, ast.Name) and a.id == "keypoints" for a in node.args):
                spots = list(node.args)
            for c in spots:
                if isinstance(c, ast.Constant) and type(c.value) is int and c.value == k:
                    c.value = k2
    return ast.unparse(tree), ref.constraint, int(k), k2


def _from_base(base, config):
    from pipeline.graph.trial import Trial  # heavy: the stage graph loads pipeline.sim (open3d)

    t = Trial(config, world=base.world)
    t.sim_private = base.sim_private
    for s in SHARED:
        t.restore(s, base.outputs[s], backend=base.records[s].backend, version=1,
                  programs=list(base.programs) if s == "constraints" else None)
    return t


def _run_rest(t, ctx=None):
    for s in STAGES:
        if t.state(s) not in ("done", "reused"):
            t.run_stage(s, ctx or StageContext())


def inject(base, cause: str, rng) -> tuple[Any, str]:
    """A new trial from `base` with `cause` injected, run to the end; (trial, what was injected)."""
    cfg = base.config
    t = _from_base(base, cfg)
    if cause == "defect":
        labels = base.sim_private.labels
        bad = [i for i, lab in enumerate(labels) if lab != "clean"]
        rng.shuffle(bad)
        scores = base.outputs["plausibility"]
        for d in bad:
            s = np.array(scores.plausibility.s_vis, dtype=np.float64)
            s[d] = s.min() - 1e-3
            forced = Scores(plausibility=replace(scores.plausibility, s_vis=s), diagnostics=scores.diagnostics)
            t.restore("plausibility", forced, backend=base.records["plausibility"].backend, version=2)
            t.run_stage("tracking")
            t.run_stage("depth")
            c = t.costs_for([d])[d]
            if np.isfinite(c.total) and not c.errors:
                if c.total > cfg.eps:
                    t.set_config(eps=float(c.total))
                _run_rest(t)
                return t, f"rollout {d} ({labels[d]}) forced through selection (cost {c.total:.3g})"
        _run_rest(t)
        return t, "no defective rollout with a finite cost: nothing forced"
    if cause == "referring":
        prog, kp = base.program, base.outputs["keypoints"]
        made = wrong_keypoint_program(prog.source, prog, kp, base.outputs["observation"].instance_names, rng)
        if made is None:
            _run_rest(t)
            return t, "no constraint reads the grasped object: nothing changed"
        src, name, k, k2 = made
        t.set_program(src, origin="edit", backend="bench:wrong-keypoint", metadata=base.vlm_metadata)
        _run_rest(t)
        return t, f"{name} reads keypoint {k2} ({kp.object_names[k2]}) where it read {k} ({kp.object_names[k]})"
    if cause == "depth":
        t.backends.depth = RadialWarpDepth(t.backends.depth)
        _run_rest(t)
        return t, f"depth warped radially ({WARP_CORNER:.0%} at the corners) and its scale creeping {SCALE_DRIFT:.0%}"
    if cause == "grasp":
        for s in ("tracking", "depth", "selection", "grasp"):
            t.run_stage(s)
        g = t.outputs.get("grasp")
        if g is None:
            _run_rest(t)
            return t, "no grasp: nothing moved"
        T = np.array(g.T_world_grasp, dtype=np.float64)
        side = T[:3, 0].copy()  # along the closing axis, past the far side of what the fingers closed on
        side[2] = 0.0
        side = side / (np.linalg.norm(side) or 1.0)
        _, lo, hi, _n = grasp_hold(g, grasped_surface(g, base.outputs["observation"]))
        shift = (abs(lo) if np.isfinite(lo) else GRASP_SHIFT_M) + GRASP_BEYOND_M
        T[:3, 3] -= shift * side
        moved = replace(g, T_world_grasp=T, contacts=np.asarray(g.contacts) - shift * side)
        t.restore("grasp", moved, backend=t.records["grasp"].backend, version=2)
        _run_rest(t)
        return t, f"grasp moved {shift * 100:.1f} cm along its closing axis, {GRASP_BEYOND_M * 100:.1f} cm past the object"
    raise ValueError(f"cause {cause!r}: expected one of {CAUSES}")


def bench_triage(tasks: tuple[str, ...] = TASKS, seeds: tuple[int, ...] = tuple(range(200, 210)), bases: int = 14,
                 quiet: bool = False) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); the JSON has `agreement` and `confusion`."""
    from pipeline.graph.trial import Trial  # heavy: the stage graph loads pipeline.sim (open3d)
    from pipeline.sim import make_world  # heavy: open3d

    progress = TerminalProgress(quiet=quiet)
    t0 = time.perf_counter()
    rows, skipped = [], []
    pairs = [(task, seed) for seed in seeds for task in tasks]
    n_base = 0
    for task, seed in pairs:
        if n_base >= bases:
            break
        cfg = PipelineConfig(task=task, seed=seed)
        base = Trial(cfg, world=make_world(task, seed, cfg.width, cfg.height))
        progress.begin(f"{task} s{seed}")
        try:
            _run_rest(base)
            ex = base.outputs.get("execute")
            if ex is None or not ex.verdict.success:
                skipped.append({"task": task, "seed": seed, "why": ex.verdict.reason if ex else "not executed"})
                progress.end(f"  {task} seed {seed}: clean run fails, not a base")
                continue
            n_base += 1
            rng = np.random.default_rng([seed, TASKS.index(task)])
            for cause in CAUSES:
                tt, what = (base, "nothing") if cause == "clean" else inject(base, cause, rng)
                try:
                    tri = triage(stored_from_trial(tt, f"{task}-s{seed}-{cause}"))
                    ex = tt.outputs.get("execute") if tt.state("execute") == "done" else None
                    rows.append({"task": task, "seed": seed, "cause": cause, "expected": EXPECTED[cause],
                                 "suggested": tri.mode, "confidence": tri.confidence, "outcome": tri.outcome,
                                 "injected": what, "agree": tri.mode == EXPECTED[cause],
                                 "evidence": tri.evidence[0].text if tri.evidence else "", "scores": tri.scores,
                                 "verdict": "" if ex is None else ex.verdict.reason})
                    mark = "ok  " if rows[-1]["agree"] else ("(succeeded)" if tri.outcome == "success" else "MISS")
                    progress.end(f"  {task} s{seed} {cause:<9} -> {tri.mode or 'none':<24} {mark} "
                                 f"{rows[-1]['evidence'][:110]}")
                finally:
                    if tt is not base:
                        tt.close()
        finally:
            base.close()
    labels = [str(m) for m in MODES] + ["none"]
    confusion = {c: {m: 0 for m in labels} for c in CAUSES}
    for r in rows:
        if not (r["cause"] != "clean" and r["outcome"] == "success"):
            confusion[r["cause"]][r["suggested"] or "none"] += 1
    still_ok = [r for r in rows if r["cause"] != "clean" and r["outcome"] == "success"]
    judged = [r for r in rows if not (r["cause"] != "clean" and r["outcome"] == "success")]
    return {"agreement": sum(r["agree"] for r in judged) / len(judged) if judged else 0.0, "trials": len(judged),
            "agreement_all": sum(r["agree"] for r in rows) / len(rows) if rows else 0.0, "trials_all": len(rows),
            "bases": n_base,
            "confusion": confusion, "per_cause": {c: sum(r["agree"] for r in judged if r["cause"] == c) /
                                                  max(1, sum(r["cause"] == c for r in judged)) for c in CAUSES},
            "injected_but_succeeded": len(still_ok), "skipped_bases": skipped, "rows": rows,
            "wall_s": round(time.perf_counter() - t0, 1)}


def format_bench_triage(result: dict[str, Any]) -> str:
    """The confusion matrix (rows: injected cause; columns: suggested mode) and the agreement."""
    cols = [str(m) for m in MODES] + ["none"]
    short = {"video-generation-quality": "video", "vlm-keypoint-referring": "referring",
             "retargeting-failure": "retarget", "depth-estimation": "depth", "other": "other", "none": "none"}
    lines = ["| injected \\ suggested | " + " | ".join(short[c] for c in cols) + " | agree |",
             "|---|" + "---|" * (len(cols) + 1)]
    for cause, row in result["confusion"].items():
        lines.append(f"| {cause} | " + " | ".join(str(row[c]) for c in cols) +
                     f" | {result['per_cause'][cause]:.0%} |")
    lines.append("")
    lines.append(f"agreement {result['agreement']:.1%} over {result['trials']} trials that failed as injected, and "
                 f"the clean controls ({result['bases']} bases; {len(result['skipped_bases'])} candidate bases "
                 f"skipped: their clean run fails)")
    lines.append(f"{result['injected_but_succeeded']} injected trial(s) still succeeded and are left out of the "
                 f"matrix; counting them as misses, agreement {result['agreement_all']:.1%} over "
                 f"{result['trials_all']}; {result['wall_s']} s")
    return "\n".join(lines)
