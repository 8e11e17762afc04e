"""`emboalign-viz report` over a real store with fake trials (see fakes.trials_store for the cases)."""

from __future__ import annotations

import csv
import io
import json

import cv2
import numpy as np
import pytest

from emboalign_viz.report import build_report, report_cli, write_report
from emboalign_viz.store import Annotation, AnnotationStore
from tests.annotations.fakes import trials_store  # noqa: F401  (fixture)


def _cells(table, label):
    row = next(r for r in table.rows if r.label == label)
    return {c: str(row.cells[c]) for c in table.columns}, row.average


def _trial(report, ids, name):
    return next(t for t in report.trials if t.session_id == ids[name])


def test_outcome_precedence_and_majority(trials_store):
    root, ids = trials_store
    r = build_report(root)
    assert {t.session_id for t in r.trials} == {ids[n] for n in ("s1", "s2", "s3", "s4", "s5", "s7", "s8", "b1", "b2")}
    assert r.skipped == 1  # s6: neither executed nor labelled
    s1 = _trial(r, ids, "s1")
    assert (s1.success, s1.failure_mode, s1.decided_by) == (False, "video-generation-quality",
                                                            "majority of 2 annotators (0 success, 2 failure)")
    assert [(a.author, a.failure_mode) for a in s1.labels] == [("alice", "video-generation-quality"),
                                                              ("bob", "video-generation-quality")]
    assert [a.outdated for a in s1.labels] == [False, True]  # bob labelled against other params
    assert s1.machine.source == "kinematic-sim" and s1.machine.success  # shown, but the people decide
    s3 = _trial(r, ids, "s3")
    assert s3.success and s3.decided_by == "annotation by alice" and not s3.machine.success
    s4 = _trial(r, ids, "s4")  # the real robot outranks the later kinematic check
    assert (s4.success, s4.decided_by, s4.failure_mode) == (False, "real-robot verdict", "unlabelled")
    assert [(v.source, v.success) for v in s4.verdicts] == [("real-robot", False), ("kinematic-sim", True)]
    s7 = _trial(r, ids, "s7")
    assert (s7.success, s7.decided_by) == (False, "human verdict")
    s8 = _trial(r, ids, "s8")  # 1-1 tie counts as a failure; the failing annotator's mode
    assert (s8.success, s8.majority, s8.failure_mode) == (False, False, "depth-estimation")
    assert _trial(r, ids, "s2").decided_by == "kinematic-sim verdict"


def test_success_table_numbers(trials_store):
    root, _ = trials_store
    t = build_report(root).success
    assert t.columns == ("stack", "press", "hammer", "place-securely", "open-lid", "pour")
    assert [r.label for r in t.rows] == ["This tool's trials", "Machine verdicts", "Annotator alice",
                                         "Annotator bob", "Annotator majority (tie = failure)"]
    cells, avg = _cells(t, "This tool's trials")
    assert cells == {"stack": "1/2", "press": "1/2", "hammer": "0/1", "place-securely": "0/1", "open-lid": "-",
                     "pour": "0/1"}
    assert avg == pytest.approx(20.0)
    cells, avg = _cells(t, "Machine verdicts")
    assert cells == {"stack": "2/2", "press": "0/1", "hammer": "0/1", "place-securely": "1/1", "open-lid": "-",
                     "pour": "-"}
    assert avg == pytest.approx(50.0)
    assert _cells(t, "Annotator alice")[0] == {"stack": "0/1", "press": "2/2", "hammer": "-", "place-securely": "-",
                                               "open-lid": "-", "pour": "0/1"}
    assert _cells(t, "Annotator bob")[0]["press"] == "0/1"
    assert _cells(t, "Annotator majority (tie = failure)")[0]["press"] == "1/2"


def test_failure_mode_percentages(trials_store):
    root, _ = trials_store
    b = build_report(root).failure_modes
    assert b.failed == 5
    assert b.counts == {"video-generation-quality": 1, "vlm-keypoint-referring": 1, "retargeting-failure": 0,
                        "depth-estimation": 1, "other": 0, "unlabelled": 2}
    assert b.percent == pytest.approx({"video-generation-quality": 20.0, "vlm-keypoint-referring": 20.0,
                                       "retargeting-failure": 0.0, "depth-estimation": 20.0, "other": 0.0,
                                       "unlabelled": 40.0})


def test_benchmark_sessions_are_reported_apart(trials_store):
    root, ids = trials_store
    r = build_report(root)
    assert not any(t.benchmark for t in r.trials if t.session_id in {ids["s1"], ids["s2"]})
    bt = r.benchmark_success
    assert [row.label for row in bt.rows] == ["Constr.-only", "Video-only", "+ Selection", "+ Opt",
                                              "Benchmark trials (outcome)"]
    got = {row.label: (str(row.cells["stack"]), str(row.cells["pour"]), row.average) for row in bt.rows}
    assert got == {"Constr.-only": ("0/1", "1/1", 50.0), "Video-only": ("0/1", "0/1", 0.0),
                   "+ Selection": ("1/1", "0/1", 50.0), "+ Opt": ("1/1", "0/1", 50.0),
                   "Benchmark trials (outcome)": ("1/1", "0/1", 50.0)}
    assert r.benchmark_failure_modes.failed == 1 and r.benchmark_failure_modes.percent["unlabelled"] == 100.0
    # The real-trial table never counts them ...
    assert str(r.success.rows[0].cells["stack"]) == "1/2"
    # ... unless asked to.
    merged = build_report(root, include_benchmark=True)
    assert str(merged.success.rows[0].cells["stack"]) == "2/3" and str(merged.success.rows[0].cells["pour"]) == "0/2"


def test_filters_by_task_tag_and_author(trials_store):
    root, ids = trials_store
    r = build_report(root, tasks=["press"])
    assert {t.session_id for t in r.trials} == {ids["s3"], ids["s8"]} and r.benchmark_success is None
    r = build_report(root, tags=["benchmark"])
    assert {t.session_id for t in r.trials} == {ids["b1"], ids["b2"]}
    assert r.success.rows[0].total.trials == 0 and r.failure_modes.failed == 0
    r = build_report(root, authors=["bob"])
    assert {t.session_id for t in r.trials} == {ids["s1"], ids["s8"]}
    s8 = _trial(r, ids, "s8")
    assert s8.decided_by == "annotation by bob" and [a.author for a in s8.labels] == ["bob"]
    assert r.failure_modes.counts["depth-estimation"] == 1 and r.failure_modes.counts["video-generation-quality"] == 1
    with pytest.raises(ValueError, match="task: unknown task 'stak'"):
        build_report(root, tasks=["stak"])


def test_files_written(trials_store, tmp_path):
    root, ids = trials_store
    paths = write_report(build_report(root), tmp_path / "out")
    names = sorted(p.name for p in paths)
    assert names == ["benchmark_by_task.png", "failure_modes.csv", "failure_modes.png", "report.json", "report.md",
                     "success.csv", "success_by_task.png", "trials.csv"]
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| Method | Stack | Press | Ham. | Place | Open | Pour | Avg. |" in md
    assert "| This tool's trials | 1/2 | 1/2 | 0/1 | 0/1 | - | 0/1 | 20.0% |" in md
    assert "| Video generation quality | 1 | 20.00% |" in md and "| Unlabelled | 2 | 40.00% |" in md
    assert "| Variant | Stack | Press |" in md and "| + Opt | 1/1 | - | - | - | - | 0/1 | 50.0% |" in md
    assert "real-robot: failure" in md and "human: failure" in md and "![Failure modes](failure_modes.png)" in md

    rows = list(csv.DictReader(io.StringIO((tmp_path / "out" / "success.csv").read_text())))
    head = {(r["table"], r["task"]): r for r in rows if r["row"] == "This tool's trials"}
    assert (head["trials", "stack"]["successes"], head["trials", "stack"]["trials"]) == ("1", "2")
    assert head["trials", "avg"]["success_rate_percent"] == "20.00" and head["trials", "avg"]["trials"] == "7"
    bench = {(r["row"], r["task"]): r for r in rows if r["table"] == "benchmark"}
    assert (bench["+ Opt", "stack"]["successes"], bench["+ Opt", "pour"]["successes"]) == ("1", "0")
    assert bench["Constr.-only", "avg"]["success_rate_percent"] == "50.00"
    fm = list(csv.DictReader(io.StringIO((tmp_path / "out" / "failure_modes.csv").read_text())))
    assert {(r["table"], r["failure_mode"]): r["percent"] for r in fm}[("trials", "unlabelled")] == "40.00"
    tr = {r["session_id"]: r for r in csv.DictReader(io.StringIO((tmp_path / "out" / "trials.csv").read_text()))}
    assert len(tr) == 9
    assert tr[ids["s4"]]["verdicts"] == "real-robot: failure (real-robot check); kinematic-sim: success (kinematic-sim check)"
    assert tr[ids["s1"]]["outdated_labels"] == "bob" and "alice: block melts" in tr[ids["s1"]]["notes"]
    assert tr[ids["b1"]]["variants"] == "constraints-only=failure;video-only=failure;+selection=success;+opt=success"

    for name in ("success_by_task.png", "failure_modes.png", "benchmark_by_task.png"):
        img = cv2.imread(str(tmp_path / "out" / name))
        assert img is not None and img.shape[0] > 300 and img.shape[1] > 600
        coloured = np.any(np.abs(img.astype(int) - img.mean(axis=2, keepdims=True)) > 40, axis=2)
        assert coloured.mean() > 0.01, name  # bars drawn, not only text
        assert (img < 100).all(axis=2).mean() > 0.002, name  # dark text and axes


def test_labels_of_missing_sessions_are_reported_as_problems(tmp_path):
    AnnotationStore(tmp_path).add(Annotation("20250101-000000-gone-s0-0000", "alice", "failure", "other"))
    r = build_report(tmp_path)
    assert r.trials == () and "20250101-000000-gone-s0-0000" in r.problems[0]


def test_empty_store_still_writes_a_report(tmp_path):
    paths = write_report(build_report(tmp_path / "nothing"), tmp_path / "out")
    assert cv2.imread(str(tmp_path / "out" / "failure_modes.png")) is not None
    assert "benchmark_by_task.png" not in {p.name for p in paths}
    assert "0 trial(s)" in (tmp_path / "out" / "report.md").read_text()


def test_cli_json_last_line_and_bad_task(trials_store, tmp_path):
    root, ids = trials_store
    out, err = [], []
    rc = report_cli(root, tmp_path / "r", json_out=True, tasks=["stack"], write=out.append, write_err=err.append)
    assert rc == 0
    doc = json.loads(out[-1])
    assert doc["success"]["rows"][0]["cells"]["stack"] == {"successes": 1, "trials": 2}
    assert {t["session_id"] for t in doc["trials"]} == {ids["s1"], ids["s2"], ids["b1"]}
    assert (tmp_path / "r" / "report.md").is_file()
    assert report_cli(root, tmp_path / "r2", tasks=["nope"], write=out.append, write_err=err.append) == 2
    assert "unknown task 'nope'" in err[-1]
