"""`emboalign-viz explain` and `diff` on stored sessions: two selection versions of one session, two
sessions of one scene, and the refusals."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from emboalign_viz.app.program_edits import ProgramEdit, apply_edit
from emboalign_viz.app.restore import trial_from_session
from emboalign_viz.cli.main import main
from emboalign_viz.runner import SessionRecorder, run_headless
from emboalign_viz.store import SessionStore
from pipeline.core.config import PipelineConfig

SMALL = dict(n_rollouts=6, n_frames=24, lift_all=True)


@pytest.fixture(scope="module")
def edited(tmp_path_factory):
    """A stored session whose selection was re-run with eps so small that nothing is accepted (version 2)."""
    root = tmp_path_factory.mktemp("store")
    out = run_headless(PipelineConfig(task="stack", seed=0, **SMALL), store=root, rerun=False)
    session = SessionStore(root).open(out["session"])
    trial = trial_from_session(session)
    trial.on_record = SessionRecorder(trial, session)
    try:
        res = apply_edit(trial, ProgramEdit(eps=1e-9), run_stage=trial.run_stage)
    finally:
        trial.close()
    assert res.error is None and "selection" in res.reran
    return root, session.path, out


def _json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_explain_json_matches_the_stored_selection(edited, capsys):
    root, path, out = edited
    assert main(["explain", str(path) + "@1", "--json"]) == 0
    ex = _json(capsys)
    assert ex["accepted"] == out["accepted"] and ex["session"].endswith("@selection=1")
    lifted = [r for r in ex["rollouts"] if r["lifted"]]
    assert len(lifted) == 6  # lift_all
    for r in lifted:
        assert r["cost"] is not None and abs(sum(s["cost"] for s in r["shares"]) - r["cost"]) <= 1e-12 + 1e-9 * r["cost"]
    assert main(["explain", str(path), "--json", "--rollout", str(lifted[0]["rollout"])]) == 0
    now = _json(capsys)
    assert now["accepted"] is None and now["eps"] == 1e-9 and len(now["rollouts"]) == 1
    assert now["rollouts"][0]["accept_eps"] == lifted[0]["cost"] or now["rollouts"][0]["error"]


def test_explain_refuses_a_bad_rollout_and_a_missing_version(edited, capsys):
    root, path, out = edited
    assert main(["explain", str(path), "--rollout", "99"]) == 2
    assert "rollout 99" in capsys.readouterr().err
    assert main(["explain", str(path) + "@7"]) == 2
    assert "selection version 7" in capsys.readouterr().err


def test_diff_of_two_selection_versions_names_the_flipped_decision(edited, capsys):
    root, path, out = edited
    assert main(["diff", f"{path}@1", f"{path}@2", "--json"]) == 0
    d = _json(capsys)
    acc = out["accepted"]
    assert d["accepted"] == [acc, None] and d["eps"] == [0.01, 1e-9]
    assert d["flipped"] == ([acc] if acc is not None else [])
    assert "selection" in d["stages_differ"] and "rollouts" not in d["stages_differ"]
    row = next(r for r in d["rollouts"] if r["rollout"] == acc)
    assert row["status"] == ["accepted", "rejected"] and row["cost"][0] == row["cost"][1]
    assert all(r["s_vis"][0] == r["s_vis"][1] for r in d["rollouts"])
    assert main(["diff", f"{path}@1", f"{path}@2"]) == 0
    text = capsys.readouterr().out
    assert f"rollout {acc}: accepted -> rejected" in text and "verdict A:" in text


def test_diff_of_the_same_scene_measures_the_trajectories(edited, tmp_path, capsys):
    root, path, out = edited
    other = run_headless(PipelineConfig(task="stack", seed=0, **{**SMALL, "n_rollouts": 6}), store=tmp_path,
                         rerun=False)
    assert main(["diff", f"{path}@1", other["session"], "--json"]) == 0
    d = _json(capsys)
    assert {t["name"] for t in d["trajectories"]} == {"xi0", "xi*"}
    for t in d["trajectories"]:  # the same seed and config: the same trajectories
        assert t["position_max_m"] == pytest.approx(0.0, abs=1e-9)


def test_diff_refuses_two_tasks_or_two_scenes(edited, tmp_path, capsys):
    root, path, out = edited
    a = run_headless(PipelineConfig(task="stack", seed=1, n_rollouts=2, n_frames=24), store=tmp_path, rerun=False)
    assert main(["diff", str(path), a["session"]]) == 2
    err = capsys.readouterr().err
    assert "different scenes" in err
    b = run_headless(replace(PipelineConfig(task="press", seed=0, n_rollouts=2, n_frames=24)), store=tmp_path,
                     rerun=False)
    assert main(["diff", str(path), b["session"]]) == 2
    assert "task 'stack'" in capsys.readouterr().err
