"""Benchmarks: the component ablation over the six tasks, and the two speed benchmarks.

Speed benchmarks print a ratio against a baseline measured in the same run; nothing here asserts a
time.
"""

from __future__ import annotations

import sys
import time
from collections import Counter, defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from emboalign_viz.bench.defects import roc_auc, rollout_rows
from emboalign_viz.bench.optimize import bench_optimize
from emboalign_viz.bench.rescore import bench_rescore
from emboalign_viz.bench.trials import trial_config
from emboalign_viz.runner import run_headless
from pipeline.constraints import Sandbox
from pipeline.core.config import TASKS
from pipeline.graph.ablation import VARIANTS, run_variants

SHORT = {"stack": "Stack", "press": "Press", "hammer": "Ham.", "place-securely": "Place",
         "open-lid": "Open", "pour": "Pour"}
VARIANT_NAMES = {"constraints-only": "Constr.-only", "video-only": "Video-only", "+selection": "+ Selection",
                 "+opt": "+ Opt"}


def bench_tasks(tasks: tuple[str, ...] = TASKS, trials: int = 3, store: Path | None = None,
                base_seed: int = 0, progress=None, n_rollouts: int | None = None,
                n_frames: int | None = None, seeds: tuple[int, ...] | None = None) -> dict[str, Any]:
    """Run the four ablation variants on seeded scenes of each task.

    The seeds are `seeds` when given, else the `trials` seeds from `base_seed` (the same seeds for
    every task). Each trial runs the full pipeline once with every rollout lifted (the accepted
    rollout is the same as with sequential lifting; lifting all gives the defect statistics), then
    the other variants reuse its rollouts, scores and lifting. Sessions are tagged "benchmark".
    """
    progress = progress or (lambda text: sys.stderr.write(text + "\n"))
    table: dict[str, dict[str, list[bool]]] = {v: defaultdict(list) for v in VARIANTS}
    rows_all: list[dict[str, Any]] = []
    trials_out: list[dict[str, Any]] = []
    clean_accepted = accepted_trials = 0
    accepted_labels: Counter[str] = Counter()
    clean_available = 0  # trials with at least one clean rollout
    plausibility_s: list[float] = []
    seeds = tuple(seeds) if seeds is not None else tuple(base_seed + k for k in range(trials))
    if not seeds:
        raise ValueError("bench_tasks: no seeds")
    trials = len(seeds)
    t0 = time.perf_counter()
    for task in tasks:
        for seed in seeds:
            cfg = trial_config(task, seed, n_rollouts, n_frames)
            captured: dict[str, Any] = {}

            def hook(trial, session, captured=captured):
                rec = trial.records.get("plausibility")  # before the variants re-run it as "reused" (0 s)
                captured["plausibility_s"] = None if rec is None else float(rec.duration_s)
                outcomes = run_variants(trial)
                labels = tuple(trial.sim_private.labels)
                rows = rollout_rows(trial, labels)
                captured["outcomes"] = outcomes
                captured["rows"] = rows
                session.save_json("benchmark.json", {
                    "variants": {v: asdict(o) for v, o in outcomes.items()},
                    "rollouts": [asdict(r) for r in rows],
                })

            summary = run_headless(cfg, store=store, tags=("benchmark",), rerun=False, trial_hook=hook)
            outcomes = captured["outcomes"]
            for v in VARIANTS:
                table[v][task].append(bool(outcomes[v].success))
            acc = summary["accepted"]
            clean_available += any(r.label == "clean" for r in captured["rows"])
            if acc is not None:
                accepted_trials += 1
                label = next(r.label for r in captured["rows"] if r.rollout == acc)
                clean_accepted += label == "clean"
                accepted_labels[label] += 1
            dur = captured.get("plausibility_s")
            if dur is not None:
                plausibility_s.append(float(dur))
            for r in captured["rows"]:
                rows_all.append({"task": task, "seed": seed, **asdict(r)})
            trials_out.append({"task": task, "seed": seed, "session": summary["session"], "accepted": acc,
                               "variants": {v: outcomes[v].success for v in VARIANTS}})
            progress(f"bench tasks: {task} seed {seed}: accepted {acc}, "
                     + ", ".join(f"{v} {'ok' if outcomes[v].success else 'fail'}" for v in VARIANTS))
    result = {
        "tasks": list(tasks),
        "trials": trials,
        "seeds": list(seeds),
        "table": {v: {t: sum(table[v][t]) for t in tasks} for v in VARIANTS},
        "average": {v: 100.0 * sum(sum(table[v][t]) for t in tasks) / (trials * len(tasks)) for v in VARIANTS},
        "defects": defect_statistics(rows_all),
        "defects_per_task": {t: defect_statistics([r for r in rows_all if r["task"] == t]) for t in tasks},
        "clean_accepted": {"trials_with_acceptance": accepted_trials, "clean": clean_accepted,
                           "rate": None if accepted_trials == 0 else clean_accepted / accepted_trials,
                           "trials_with_a_clean_rollout": clean_available,
                           "rate_when_clean_exists": None if clean_available == 0 else clean_accepted / clean_available},
        "accepted_defects": {lab: n for lab, n in sorted(accepted_labels.items()) if lab != "clean"},
        "plausibility_s": {"median": None if not plausibility_s else round(float(np.median(plausibility_s)), 3),
                           "max": None if not plausibility_s else round(max(plausibility_s), 3),
                           "what": "the plausibility stage's wall time per trial (s_vis of every rollout, then "
                                   "the diagnostics)"},
        "per_trial": trials_out,
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    result["targets"] = ablation_targets(result)
    return result


def ablation_targets(result: dict[str, Any]) -> dict[str, Any]:
    """Issue 10's ablation targets against a `bench_tasks` result: each with its figure and whether it holds."""
    avg = result["average"]
    ca = result["clean_accepted"]
    accepted_defects = sum(result["accepted_defects"].values())
    clean_rate = ca["rate_when_clean_exists"]
    return {
        "full_success_pct": {"figure": avg["+opt"], "target": ">= 70", "met": avg["+opt"] >= 70.0},
        "ordering": {"figure": {v: avg[v] for v in VARIANTS},
                     "target": "constraints-only < +selection < +opt and video-only < +selection",
                     "met": avg["constraints-only"] < avg["+selection"] < avg["+opt"]
                     and avg["video-only"] < avg["+selection"]},
        "defects_accepted": {"figure": accepted_defects, "target": "0", "met": accepted_defects == 0},
        "clean_accepted_pct": {"figure": None if clean_rate is None else round(100 * clean_rate, 1),
                               "target": ">= 95 of the trials with a clean rollout",
                               "met": clean_rate is not None and clean_rate >= 0.95},
    }


def seeds_text(seeds) -> str:
    """Seeds as printed: runs of consecutive seeds as A-B, the rest comma-separated."""
    parts: list[str] = []
    seeds = list(seeds)
    i = 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        parts.append(str(seeds[i]) if j == i else f"{seeds[i]}-{seeds[j]}")
        i = j + 1
    return ",".join(parts)


def defect_statistics(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per injected defect type: how often selection rejected it, by which criterion, s_vis AUC."""
    by_label: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_label[r["label"]].append(r)
    clean_scores = [r["s_vis"] for r in by_label.get("clean", [])]
    centred = _trial_centred(rows)
    clean_centred = [centred[id(r)] for r in by_label.get("clean", [])]
    out: dict[str, Any] = {}
    for label, rs in sorted(by_label.items()):
        criteria = Counter(r["criterion"].split(":")[0] for r in rs)
        constraints = Counter(r["criterion"].split(":", 1)[1] for r in rs if r["criterion"].startswith("constraint:"))
        rejected_by_cost = sum(1 for r in rs if r["criterion"].startswith("constraint:"))
        out[label] = {
            "count": len(rs),
            "accepted": sum(1 for r in rs if r["status"] == "accepted"),
            "rejected_by_constraints": rejected_by_cost,
            "rejected_by_diagnostics": criteria.get("diagnostic", 0),
            "passed_constraints_ranked_below": criteria.get("ranked-below", 0),
            "by_constraint": dict(constraints.most_common()),
            "s_vis_auc_vs_clean": None if label == "clean" else roc_auc([r["s_vis"] for r in rs], clean_scores),
            "s_vis_auc_within_trial": None if label == "clean" else roc_auc([centred[id(r)] for r in rs], clean_centred),
        }
    defective = [r["s_vis"] for r in rows if r["label"] != "clean"]
    out["_all_defects"] = {"s_vis_auc_vs_clean": roc_auc(defective, clean_scores), "count": len(defective)}
    return out


def _trial_centred(rows: list[dict[str, Any]]) -> dict[int, float]:
    """Each row's s_vis minus the median s_vis of its trial (task, seed), by id(row).

    Selection only ranks the rollouts of one trial against each other, so the AUC of these centred
    scores ("within trial") is what selection sees; the pooled AUC also compares scenes whose clean
    rollouts differ in level (a task with a fast arm move scores higher everywhere).
    """
    by_trial: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_trial[(r.get("task"), r.get("seed"))].append(r)
    out: dict[int, float] = {}
    for rs in by_trial.values():
        med = float(np.median([r["s_vis"] for r in rs]))
        for r in rs:
            out[id(r)] = float(r["s_vis"]) - med
    return out


def format_bench_tasks(result: dict[str, Any]) -> str:
    """The ablation table and the selection statistics of `bench_tasks`, as printed."""
    tasks = result["tasks"]
    k = result["trials"]
    head = f"{'Variant':<18}" + "".join(f"{SHORT.get(t, t):>8}" for t in tasks) + f"{'Avg.':>9}"
    seeds = result.get("seeds")
    where = "" if not seeds else f", seeds {seeds_text(seeds)}"
    lines = [f"Component ablation: successes out of {k} per task (embedded tabletop{where})", head, "-" * len(head)]
    for v in VARIANTS:
        lines.append(f"{VARIANT_NAMES[v]:<18}" + "".join(f"{result['table'][v][t]:>6}/{k}" for t in tasks)
                     + f"{result['average'][v]:>8.1f}%")
    lines += ["", "Selection against the injected defects (all rollouts lifted):",
              f"{'defect':<18}{'count':>6}{'accepted':>9}{'rej.cost':>9}{'rej.diag':>9}{'ranked<':>8}"
              f"{'AUC s_vis':>10}{'in trial':>9}  rejecting constraints"]
    for label, d in result["defects"].items():
        if label.startswith("_"):
            continue
        auc = "-" if d["s_vis_auc_vs_clean"] is None else f"{d['s_vis_auc_vs_clean']:.2f}"
        within = d.get("s_vis_auc_within_trial")
        within = "-" if within is None else f"{within:.2f}"
        cons = ", ".join(f"{n} x{c}" for n, c in list(d["by_constraint"].items())[:3])
        lines.append(f"{label:<18}{d['count']:>6}{d['accepted']:>9}{d['rejected_by_constraints']:>9}"
                     f"{d['rejected_by_diagnostics']:>9}{d['passed_constraints_ranked_below']:>8}{auc:>10}{within:>9}  {cons}")
    all_auc = result["defects"].get("_all_defects", {}).get("s_vis_auc_vs_clean")
    ca = result["clean_accepted"]
    lines.append(f"s_vis ROC AUC, all defects vs clean: {'-' if all_auc is None else f'{all_auc:.2f}'}")
    rate = "-" if ca["rate"] is None else f"{100 * ca['rate']:.0f}%"
    lines.append(f"accepted rollout was clean in {ca['clean']}/{ca['trials_with_acceptance']} trials with an "
                 f"acceptance ({rate})")
    if "rate_when_clean_exists" in ca:
        lines.append(f"a clean rollout was accepted in {ca['clean']}/{ca['trials_with_a_clean_rollout']} trials that had one")
    if "accepted_defects" in result:
        acc = result["accepted_defects"]
        lines.append("accepted defective rollouts: " + (", ".join(f"{k} x{v}" for k, v in acc.items()) or "none"))
    ps = result.get("plausibility_s", {})
    if ps.get("median") is not None:
        lines.append(f"plausibility stage per trial: median {ps['median']:.2f} s, max {ps['max']:.2f} s")
    for name, t in result.get("targets", {}).items():
        lines.append(f"target {name}: {t['figure']} ({t['target']}: {'met' if t['met'] else 'NOT met'})")
    lines.append(f"wall {result['wall_s']:.0f} s")
    return "\n".join(lines)


def ablation_markdown(result: dict[str, Any]) -> str:
    """The ablation as a Markdown table shaped like the paper's Table 1 (variants x tasks, then Avg.)."""
    tasks, k = result["tasks"], result["trials"]
    lines = ["| Variant | " + " | ".join(SHORT.get(t, t) for t in tasks) + " | Avg. |",
             "|---|" + "---|" * (len(tasks) + 1)]
    for v in VARIANTS:
        lines.append(f"| {VARIANT_NAMES[v]} | " + " | ".join(f"{result['table'][v][t]}/{k}" for t in tasks)
                     + f" | {result['average'][v]:.1f}% |")
    return "\n".join(lines)


def bench_optimize_cli(T: int = 48) -> dict[str, Any]:
    """Eq. 6 through the real constraint sandbox, ours against SciPy SLSQP with finite differences."""
    with Sandbox() as sb:
        return bench_optimize(T=T, evaluator_factory=lambda program, grasped: sb.evaluator(program, grasped))


def bench_rescore_cli(n: int = 32, t: int = 48) -> dict[str, Any]:
    """Re-scoring n lifted rollouts of t frames after a constraint edit (`bench.rescore`)."""
    return bench_rescore(n=n, t=t)
