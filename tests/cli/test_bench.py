"""The benchmark commands: shapes of their output and the numbers they must agree on."""

from __future__ import annotations

import json

from emboalign_viz.bench.defects import roc_auc
from emboalign_viz.bench.tasks import ablation_targets, bench_tasks, defect_statistics, format_bench_tasks
from emboalign_viz.cli.main import main
from emboalign_viz.store.sessions import SessionStore
from pipeline.graph.ablation import VARIANTS


def test_roc_auc_counts_pairs():
    assert roc_auc([0.9, 0.8], [0.1, 0.2]) == 1.0
    assert roc_auc([0.1], [0.9]) == 0.0
    assert roc_auc([0.5], [0.5]) == 0.5
    assert roc_auc([0.9, 0.1], [0.5]) == 0.5
    assert roc_auc([], [0.5]) is None


def test_defect_statistics_by_criterion():
    rows = [
        {"label": "clean", "s_vis": 0.1, "status": "accepted", "criterion": "accepted"},
        {"label": "clean", "s_vis": 0.2, "status": "not-lifted", "criterion": "ranked-below"},
        {"label": "teleport", "s_vis": 0.9, "status": "rejected", "criterion": "constraint:c1"},
        {"label": "teleport", "s_vis": 0.15, "status": "rejected", "criterion": "constraint:c2"},
    ]
    d = defect_statistics(rows)
    assert d["teleport"]["count"] == 2 and d["teleport"]["rejected_by_constraints"] == 2
    assert d["teleport"]["by_constraint"] == {"c1": 1, "c2": 1}
    assert d["teleport"]["s_vis_auc_vs_clean"] == 0.75  # 0.9 beats both clean, 0.15 beats one
    assert d["clean"]["accepted"] == 1 and d["clean"]["passed_constraints_ranked_below"] == 1


def test_within_trial_auc_compares_rollouts_of_one_scene():
    """Two scenes at different levels: each teleport is above its own scene's clean rollouts, but the
    pooled AUC mixes the levels. Centred per trial, the ranking selection sees is perfect."""
    def row(task, label, s):
        return {"task": task, "seed": 0, "label": label, "s_vis": s, "status": "rejected", "criterion": "x"}
    rows = [row("a", "clean", 0.10), row("a", "clean", 0.12), row("a", "teleport", 0.20),
            row("b", "clean", 0.50), row("b", "clean", 0.52), row("b", "teleport", 0.60)]
    d = defect_statistics(rows)
    assert d["teleport"]["s_vis_auc_vs_clean"] == 0.75  # 0.20 is below both clean rollouts of scene b
    assert d["teleport"]["s_vis_auc_within_trial"] == 1.0


def _result(avg, accepted_defects, clean, with_clean):
    return {"average": dict(zip(VARIANTS, avg)), "accepted_defects": accepted_defects,
            "clean_accepted": {"rate_when_clean_exists": clean / with_clean}}


def test_ablation_targets():
    """Issue 10's targets: +Opt >= 70%, the paper's ordering, no defect accepted, a clean one in >= 95%."""
    ok = ablation_targets(_result((20.0, 30.0, 60.0, 75.0), {}, 58, 60))
    assert all(t["met"] for t in ok.values())
    assert ok["clean_accepted_pct"]["figure"] == 96.7 and ok["full_success_pct"]["figure"] == 75.0
    bad = ablation_targets(_result((65.0, 30.0, 60.0, 69.9), {"teleport": 1}, 56, 60))
    assert [k for k, t in bad.items() if not t["met"]] == ["full_success_pct", "ordering", "defects_accepted",
                                                           "clean_accepted_pct"]
    assert bad["defects_accepted"]["figure"] == 1
    # video-only must stay below +selection too
    assert not ablation_targets(_result((20.0, 61.0, 60.0, 75.0), {}, 60, 60))["ordering"]["met"]


def test_bench_tasks_small_run(tmp_path):
    result = bench_tasks(tasks=("stack",), trials=1, store=tmp_path, n_rollouts=4, n_frames=16,
                         progress=lambda text: None)
    assert set(result["table"]) == set(VARIANTS)
    for v in VARIANTS:
        assert 0 <= result["table"][v]["stack"] <= 1
    rows = sum(d["count"] for k, d in result["defects"].items() if not k.startswith("_"))
    assert rows == 4  # every rollout of the one trial is counted once
    ca = result["clean_accepted"]
    assert ca["trials_with_a_clean_rollout"] == 1 and ca["clean"] <= 1
    assert set(result["targets"]) == {"full_success_pct", "ordering", "defects_accepted", "clean_accepted_pct"}
    assert result["plausibility_s"]["median"] > 0
    text = format_bench_tasks(result)
    assert "target full_success_pct" in text and "plausibility stage per trial" in text
    assert "Constr.-only" in text and "+ Opt" in text and "/1" in text
    sessions = SessionStore(tmp_path).list()
    assert len(sessions) == 1 and "benchmark" in sessions[0].tags
    bench = SessionStore(tmp_path).open(sessions[0].path).load_json("benchmark.json")
    assert set(bench["variants"]) == set(VARIANTS)


def test_bench_tasks_seeds_cli(tmp_path, capsys):
    """`--seeds` picks the trials' seeds; the JSON keys every figure per task and defect; Table 1's shape."""
    assert main(["bench", "tasks", "--tasks", "stack", "--seeds", "7", "--n", "4", "--frames", "16",
                 "--store", str(tmp_path), "--markdown", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    out = json.loads(lines[-1])
    assert out["seeds"] == [7] and out["trials"] == 1
    assert [t["seed"] for t in out["per_trial"]] == [7]
    assert set(out["defects_per_task"]) == {"stack"}
    per_task = {k: d for k, d in out["defects_per_task"]["stack"].items() if not k.startswith("_")}
    assert sum(d["count"] for d in per_task.values()) == 4
    assert per_task == {k: d for k, d in out["defects"].items() if not k.startswith("_")}  # one task: the same
    assert "| Variant | Stack | Avg. |" in lines
    assert any(line.startswith("| + Opt | ") and line.endswith("% |") for line in lines)
    assert "seeds 7" in lines[0]


def test_bench_rescore_json(capsys):
    assert main(["bench", "rescore", "--n", "8", "--frames", "12", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"ms", "baseline_ms", "speedup"} <= set(out)
    assert out["equal"] is True and out["ms"] > 0 and out["baseline_ms"] > 0
    assert abs(out["speedup"] - out["baseline_ms"] / out["ms"]) < 0.05 * out["speedup"]


def test_bench_optimize_json(capsys):
    assert main(["bench", "optimize", "--frames", "8", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("speedup", "ours_s", "baseline_s", "ours_obj", "baseline_obj"):
        assert key in out
    assert out["ours"]["tol"] == out["baseline"]["tol"]
    assert out["ours_obj"] <= out["baseline_obj"] * 1.01 + 1e-12
    assert out["ours"]["evaluator_calls"] < out["baseline"]["evaluator_calls"]
