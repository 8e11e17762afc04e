"""The command line: headless run, JSON output, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from emboalign_viz.cli import main
from emboalign_viz.store import SessionStore, validate_session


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
