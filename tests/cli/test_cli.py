"""The command line: headless run, JSON output, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from emboalign_viz.cli.main import main
from emboalign_viz.runner import run_headless
from emboalign_viz.store import SessionStore, validate_session
from pipeline.core.config import PipelineConfig


def _last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_run_json_summary_and_session(tmp_path, capsys):
    rc = main(["run", "--task", "stack", "--seed", "0", "--store", str(tmp_path), "--n", "6",
               "--frames", "24", "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    summary = _last_json(out)
    for key in ("session", "accepted", "rejected", "cost_init", "cost_opt", "success", "backends"):
        assert key in summary
    assert "session" in out.splitlines()[1]  # the human summary comes first
    assert summary["backends"]["plausibility"].startswith("embedded:")
    assert summary["backends"]["rollouts"] == "embedded:sim-vgm"
    assert all({"index", "reason"} <= set(r) for r in summary["rejected"])
    assert len(summary["rejected"]) == 6 - (summary["accepted"] is not None)
    path = Path(summary["session"])
    assert path.parent == tmp_path
    assert validate_session(path) == []
    assert (path / "recording.rrd").stat().st_size > 100_000
    session = SessionStore(tmp_path).open(path)
    assert session.latest_record("rollouts").backend == "embedded:sim-vgm"
    if summary["success"] is not None:
        assert session.verdicts()[-1].source == "kinematic-sim"
    assert main(["session", "validate", str(path)]) == 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "--task", "juggle"], "unknown task 'juggle'"),
        (["run", "--eps", "-1"], "eps must be >= 0"),
        (["run", "--n", "0"], "N must be >= 1"),
    ],
)
def test_bad_run_input_is_a_clear_error(argv, message, tmp_path, capsys):
    rc = main(argv + ["--store", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert list(tmp_path.iterdir()) == []  # nothing was created


def test_unwritable_store_is_named(tmp_path, capsys):
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a directory")
    rc = main(["run", "--store", str(blocker / "sub"), "--n", "2", "--frames", "8"])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(blocker / "sub") in err and "not writable" in err
    assert blocker.read_text() == "not a directory"


def test_session_validate_reports_file_and_field(tmp_path, capsys):
    store = SessionStore(tmp_path)
    s = store.create(None, "do something", task="stack")
    manifest = s.path / "manifest.json"
    data = json.loads(manifest.read_text())
    data["schema_version"] = "one"
    manifest.write_text(json.dumps(data))
    rc = main(["session", "validate", str(s.path)])
    out = capsys.readouterr().out
    assert rc == 1
    assert "manifest.json" in out and "schema_version" in out


def test_real_run_recording_reads_back(tmp_path):
    """The .rrd of a real headless run holds every stage's entities with the run's values."""
    import rerun as rr  # heavy: rerun reads the recording back

    from emboalign_viz import rerun_log as rl  # heavy: loads rerun

    summary = run_headless(PipelineConfig(task="stack", seed=0, n_rollouts=4, n_frames=16,
                                          fallback="min-cost"), store=tmp_path)
    path = Path(summary["session"])
    session = SessionStore(tmp_path).open(path)
    kp = session.load_output("keypoints")
    chunks = list(rr.chunk.RrdReader(str(path / "recording.rrd")).stream())
    entities = {c.entity_path for c in chunks}
    for e in (rl.CAMERA_RGB, rl.CAMERA_DEPTH, rl.CLOUD, rl.KEYPOINTS, rl.GRASP, rl.SELECTION):
        assert e in entities, e
    assert any(e.startswith(rl.ROLLOUTS + "/") for e in entities)
    assert any(e.startswith(rl.OPTIMIZER) for e in entities)
    assert any(e.startswith(rl.TRAJECTORY) for e in entities)
    pos = []
    for c in chunks:
        if c.entity_path == rl.KEYPOINTS:
            rb = c.to_record_batch()
            name = next((n for n in rb.schema.names if n.endswith("positions")), None)
            if name:
                pos.extend(rb.column(name).to_pylist())
    assert pos, "no keypoint positions logged"
    np.testing.assert_allclose(np.asarray(pos[-1], dtype=float), kp.xyz, atol=1e-5)
    assert (path / "recording.rrd").stat().st_size < 40e6


GOOD = '''
def stage1_subgoal_constraint1(end_effector, keypoints):
    """Keypoint 1 sits 5 cm above keypoint 0."""
    return abs(keypoints[1][2] - keypoints[0][2] - 0.05) - 0.01


def stage1_path_constraint1(end_effector, keypoints):
    """The gripper stays above the table."""
    return -end_effector[2]
'''


def test_constraints_check_exit_codes(tmp_path, capsys):
    prog = tmp_path / "prog.py"
    prog.write_text(GOOD)
    kps = tmp_path / "kps.json"
    kps.write_text(json.dumps([[0.4, 0.0, 0.02], [0.4, 0.0, 0.07]]))
    assert main(["constraints", "check", str(prog), "--keypoints", str(kps), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    values = {r["name"]: r["value"] for r in report["rows"]}
    assert abs(values["stage1_subgoal_constraint1"] - (-0.01)) < 1e-9
    assert abs(values["stage1_path_constraint1"] - (-0.02)) < 1e-9  # ee defaults to keypoint 0
    assert main(["constraints", "check", str(prog), "--keypoints", str(kps), "--ee", "0,0,0.3"]) == 0
    assert "stage1_path_constraint1" in capsys.readouterr().out
    bad = tmp_path / "bad.py"
    bad.write_text(GOOD + "\n\ndef stage1_path_constraint2(end_effector, keypoints):\n"
                   '    """Sneaky."""\n    return open("/etc/passwd") and 0.0\n')
    assert main(["constraints", "check", str(bad), "--keypoints", str(kps)]) == 1
    out = capsys.readouterr().out
    assert "stage1_path_constraint2" in out and "open" in out
    assert main(["constraints", "check", str(prog), "--keypoints", str(tmp_path / "missing.json")]) == 2
    assert "missing.json" in capsys.readouterr().err
    assert main(["constraints", "check", str(prog), "--keypoints", str(kps), "--ee", "1,2"]) == 2
