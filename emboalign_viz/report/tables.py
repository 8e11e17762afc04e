"""`emboalign-viz report`: success tables and the failure-mode breakdown over the stored trials.

A trial is one session that was executed (it has a verdict) or labelled by a person (it has an
annotation). Its outcome is decided in this order (docs/annotations.md, "Report"):

1. human annotations (`emboalign_viz.store.annotations`): each author's newest label; with several
   authors the majority, a tie counting as a failure (a trial is a success only when most of its
   annotators say so);
2. else the newest verdict whose source is ``human``;
3. else the machine verdict of the highest-fidelity source present (real robot, then simulated
   controller, then kinematic sim), the newest of that source.

Every verdict is listed with its source in ``trials.csv`` and the Markdown. Sessions tagged
``benchmark`` are reported apart from real trials; when they carry ``benchmark.json`` (written by
`emboalign-viz bench tasks`) their table has one row per ablation variant, like the paper's
"Video vs. Constraints" table.

Charts are drawn with OpenCV (matplotlib is not a dependency).
"""

from __future__ import annotations

import csv
import io
import json
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import cv2
import numpy as np

from emboalign_viz.store.annotations import FAILURE_MODE_LABELS, FAILURE_MODES, Annotation, AnnotationStore, annotation_context
from emboalign_viz.store.schema import SessionError
from emboalign_viz.store.sessions import Session, SessionStore, atomic_write_bytes, default_store_root
from pipeline.core.config import TASKS

BENCHMARK_TAG = "benchmark"
BENCHMARK_FILE = "benchmark.json"
OTHER_TASK = "other"  # sessions without a sim task (real or imported scenes)
UNLABELLED = "unlabelled"
TASK_LABELS: dict[str, str] = {"stack": "Stack", "press": "Press", "hammer": "Ham.", "place-securely": "Place",
                               "open-lid": "Open", "pour": "Pour", OTHER_TASK: "Other"}
VARIANT_LABELS: dict[str, str] = {"constraints-only": "Constr.-only", "video-only": "Video-only",
                                  "+selection": "+ Selection", "+opt": "+ Opt"}
MACHINE_SOURCES: tuple[str, ...] = ("real-robot", "simulated-controller", "kinematic-sim")  # most trusted first
BREAKDOWN_MODES: tuple[str, ...] = (*FAILURE_MODES, UNLABELLED)
MODE_LABELS: dict[str, str] = {**FAILURE_MODE_LABELS, UNLABELLED: "Unlabelled"}
HEADLINE_ROW = "This tool's trials"

# ----------------------------------------------------------------------------------------------
# Report data
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VerdictEntry:
    """One verdict of a session, as the manifest lists it."""

    source: str  # "kinematic-sim" | "simulated-controller" | "real-robot" | "human"
    success: bool
    reason: str
    recorded: str
    author: str = ""


@dataclass(frozen=True)
class AuthorLabel:
    """One author's current annotation of a trial."""

    author: str
    success: bool
    failure_mode: str | None
    note: str
    created: str
    row_id: int
    outdated: bool  # made against an older constraint version or other parameters


@dataclass(frozen=True)
class Trial:
    """One reported trial (session) and how its outcome was decided."""

    session_id: str
    task: str  # a sim task, or OTHER_TASK
    tags: tuple[str, ...]
    benchmark: bool
    success: bool
    decided_by: str  # e.g. "annotation by alice", "majority of 2 annotators (1 success, 1 failure)", "kinematic-sim verdict"
    failure_mode: str | None  # one of BREAKDOWN_MODES for a failed trial, None for a success
    labels: tuple[AuthorLabel, ...]  # by author
    majority: bool | None  # the annotators' majority (tie -> failure); None without annotations
    machine: VerdictEntry | None  # the machine verdict that would decide without people
    verdicts: tuple[VerdictEntry, ...]  # every verdict, oldest first
    variants: dict[str, bool] = field(default_factory=dict)  # benchmark.json: variant -> success


@dataclass(frozen=True)
class Cell:
    successes: int
    trials: int

    @property
    def rate(self) -> float | None:
        return None if self.trials == 0 else self.successes / self.trials

    def __str__(self) -> str:
        return f"{self.successes}/{self.trials}" if self.trials else "-"


@dataclass(frozen=True)
class SuccessRow:
    label: str
    cells: dict[str, Cell]  # by task column

    @property
    def total(self) -> Cell:
        return Cell(sum(c.successes for c in self.cells.values()), sum(c.trials for c in self.cells.values()))

    @property
    def average(self) -> float | None:
        """Mean of the per-task success rates (percent) over the tasks with trials, as the paper's Avg."""
        rates = [c.rate for c in self.cells.values() if c.rate is not None]
        return None if not rates else 100.0 * sum(rates) / len(rates)


@dataclass(frozen=True)
class SuccessTable:
    title: str
    columns: tuple[str, ...]  # task ids
    rows: tuple[SuccessRow, ...]
    row_header: str = "Method"  # the first column's heading ("Variant" for the ablation table)


@dataclass(frozen=True)
class FailureBreakdown:
    """Failure modes over the failed trials of a set (percentages sum to 100 when any failed)."""

    failed: int
    counts: dict[str, int]  # by BREAKDOWN_MODES

    @property
    def percent(self) -> dict[str, float]:
        return {m: (100.0 * n / self.failed if self.failed else 0.0) for m, n in self.counts.items()}


@dataclass(frozen=True)
class Report:
    generated: str
    store: str
    filters: dict[str, Any]
    trials: tuple[Trial, ...]
    success: SuccessTable  # real trials (plus benchmark ones with include_benchmark)
    failure_modes: FailureBreakdown
    benchmark_success: SuccessTable | None  # sessions tagged "benchmark", apart
    benchmark_failure_modes: FailureBreakdown | None
    authors: tuple[str, ...]
    skipped: int  # sessions in the filters with neither a verdict nor an annotation
    problems: tuple[str, ...]  # unreadable sessions, malformed benchmark.json, labels of missing sessions

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON of the whole report (what `--json` prints)."""
        return {
            "generated": self.generated, "store": self.store, "filters": self.filters,
            "authors": list(self.authors), "skipped": self.skipped, "problems": list(self.problems),
            "success": _table_dict(self.success), "failure_modes": _breakdown_dict(self.failure_modes),
            "benchmark_success": None if self.benchmark_success is None else _table_dict(self.benchmark_success),
            "benchmark_failure_modes": None if self.benchmark_failure_modes is None
            else _breakdown_dict(self.benchmark_failure_modes),
            "trials": [_trial_dict(t) for t in self.trials],
        }


def _table_dict(t: SuccessTable) -> dict[str, Any]:
    return {"title": t.title, "row_header": t.row_header, "columns": list(t.columns), "rows": [
        {"label": r.label, "cells": {c: {"successes": r.cells[c].successes, "trials": r.cells[c].trials}
                                     for c in t.columns},
         "average_percent": r.average, "successes": r.total.successes, "trials": r.total.trials}
        for r in t.rows]}


def _breakdown_dict(b: FailureBreakdown) -> dict[str, Any]:
    return {"failed": b.failed, "counts": dict(b.counts), "percent": b.percent}


def _trial_dict(t: Trial) -> dict[str, Any]:
    return {
        "session_id": t.session_id, "task": t.task, "tags": list(t.tags), "benchmark": t.benchmark,
        "success": t.success, "decided_by": t.decided_by, "failure_mode": t.failure_mode, "majority": t.majority,
        "labels": [vars(a) for a in t.labels], "machine": None if t.machine is None else vars(t.machine),
        "verdicts": [vars(v) for v in t.verdicts], "variants": dict(t.variants),
    }


# ----------------------------------------------------------------------------------------------
# Building
# ----------------------------------------------------------------------------------------------


def _verdict_entries(session: Session) -> list[VerdictEntry]:
    out = [VerdictEntry(source=v["source"], success=bool(v["success"]), reason=v.get("reason", ""),
                        recorded=v.get("recorded", ""), author=v.get("author") or "")
           for v in session.manifest["verdicts"]]
    if not out:
        ex = session.latest_record("execute", "done")
        if ex is not None and "success" in ex.summary:
            out.append(VerdictEntry(source=ex.summary.get("source", "kinematic-sim"), success=bool(ex.summary["success"]),
                                    reason=f"execute v{ex.version} (no verdict entry)", recorded=ex.started))
    return out


def _majority_mode(labels: Sequence[AuthorLabel]) -> str:
    """The failure mode most failing annotators gave; a tie goes to the newest label among the tied."""
    modes = [a for a in labels if not a.success and a.failure_mode]
    if not modes:
        return UNLABELLED
    counts = Counter(a.failure_mode for a in modes)
    best = max(counts.values())
    return max((a for a in modes if counts[a.failure_mode] == best), key=lambda a: a.row_id).failure_mode


def _benchmark_variants(session: Session, problems: list[str]) -> dict[str, bool]:
    if not (session.path / BENCHMARK_FILE).is_file():
        return {}
    try:
        doc = session.load_json(BENCHMARK_FILE)
    except SessionError as e:
        problems.append(str(e))
        return {}
    variants = doc.get("variants") if isinstance(doc, dict) else None
    out: dict[str, bool] = {}
    if isinstance(variants, dict):
        for name, v in variants.items():
            ok = v.get("success") if isinstance(v, dict) else v
            if isinstance(ok, bool):
                out[str(name)] = ok
            else:
                problems.append(f"{session.path / BENCHMARK_FILE}: variants.{name}.success: expected a boolean")
    else:
        problems.append(f"{session.path / BENCHMARK_FILE}: variants: expected an object of variant -> result")
    return out


def build_trial(session: Session, annotations: Iterable[Annotation], problems: list[str] | None = None) -> Trial | None:
    """The reported trial of one session from its current annotations; None if neither executed nor labelled."""
    problems = [] if problems is None else problems
    verdicts = _verdict_entries(session)
    version, params = annotation_context(session)
    labels = tuple(sorted((AuthorLabel(author=a.author, success=a.outcome == "success", failure_mode=a.failure_mode,
                                       note=a.note, created=a.created or "", row_id=a.id or 0,
                                       outdated=AnnotationStore.is_outdated(a, version, params))
                           for a in annotations), key=lambda a: a.author))
    human = [v for v in verdicts if v.source == "human"]
    machine_all = [v for v in verdicts if v.source in MACHINE_SOURCES]
    machine = None
    if machine_all:
        best = min(MACHINE_SOURCES.index(v.source) for v in machine_all)
        machine = [v for v in machine_all if MACHINE_SOURCES.index(v.source) == best][-1]
    majority = None
    if labels:
        n_ok = sum(a.success for a in labels)
        majority = n_ok > len(labels) - n_ok
        success = majority
        decided_by = (f"annotation by {labels[0].author}" if len(labels) == 1 else
                      f"majority of {len(labels)} annotators ({n_ok} success, {len(labels) - n_ok} failure)")
    elif human:
        success, decided_by = human[-1].success, "human verdict"
    elif machine is not None:
        success, decided_by = machine.success, f"{machine.source} verdict"
    else:
        return None
    tags = tuple(session.manifest["tags"])
    benchmark = BENCHMARK_TAG in tags
    task = session.manifest["task"] if session.manifest["task"] in TASKS else OTHER_TASK
    return Trial(
        session_id=session.session_id, task=task, tags=tags, benchmark=benchmark, success=success,
        decided_by=decided_by, failure_mode=None if success else _majority_mode(labels), labels=labels,
        majority=majority, machine=machine, verdicts=tuple(verdicts),
        variants=_benchmark_variants(session, problems) if benchmark else {},
    )


def _columns(trials: Sequence[Trial]) -> tuple[str, ...]:
    extra = (OTHER_TASK,) if any(t.task == OTHER_TASK for t in trials) else ()
    return (*TASKS, *extra)


def _row(label: str, columns: Sequence[str], outcomes: Iterable[tuple[str, bool]]) -> SuccessRow:
    k: Counter = Counter()
    n: Counter = Counter()
    for task, ok in outcomes:
        n[task] += 1
        k[task] += bool(ok)
    return SuccessRow(label, {c: Cell(k[c], n[c]) for c in columns})


def success_table(title: str, trials: Sequence[Trial], headline: str = HEADLINE_ROW) -> SuccessTable:
    """Rows: the decided outcome; with people's labels, the machine verdicts; with 2+ annotators, each and the majority."""
    cols = _columns(trials)
    rows = [_row(headline, cols, ((t.task, t.success) for t in trials))]
    if any(t.labels for t in trials) and any(t.machine for t in trials):
        rows.append(_row("Machine verdicts", cols, ((t.task, t.machine.success) for t in trials if t.machine)))
    authors = sorted({a.author for t in trials for a in t.labels})
    if len(authors) >= 2:
        for author in authors:
            rows.append(_row(f"Annotator {author}", cols,
                             ((t.task, a.success) for t in trials for a in t.labels if a.author == author)))
        rows.append(_row("Annotator majority (tie = failure)", cols,
                         ((t.task, t.majority) for t in trials if t.majority is not None)))
    return SuccessTable(title, cols, tuple(rows))


def benchmark_table(trials: Sequence[Trial]) -> SuccessTable:
    """One row per ablation variant found in benchmark.json (paper order first), then the trials' outcomes."""
    cols = _columns(trials)
    names = [v for v in VARIANT_LABELS if any(v in t.variants for t in trials)]
    names += sorted({v for t in trials for v in t.variants} - set(names))
    rows = [_row(VARIANT_LABELS.get(v, v), cols, ((t.task, t.variants[v]) for t in trials if v in t.variants))
            for v in names]
    rows.append(_row("Benchmark trials (outcome)", cols, ((t.task, t.success) for t in trials)))
    return SuccessTable("Benchmark sessions (tagged benchmark)", cols, tuple(rows), row_header="Variant")


def failure_breakdown(trials: Sequence[Trial]) -> FailureBreakdown:
    failed = [t for t in trials if not t.success]
    counts = Counter(t.failure_mode for t in failed)
    return FailureBreakdown(len(failed), {m: counts.get(m, 0) for m in BREAKDOWN_MODES})


def build_report(store_root: Path | str | None, *, tasks: Sequence[str] | None = None,
                 tags: Sequence[str] | None = None, authors: Sequence[str] | None = None,
                 include_benchmark: bool = False) -> Report:
    """Summarise every executed or annotated session of a store.

    Args:
        store_root: the session store (None: the default store).
        tasks: keep sessions of these tasks (``other`` = no sim task); None keeps all.
        tags: keep sessions that carry every one of these tags.
        authors: count only these annotators' labels, and keep only sessions they labelled.
        include_benchmark: also count benchmark sessions in the main tables (they are always
            reported in their own section too).

    Raises:
        ValueError: an unknown task name in ``tasks``.
    """
    store = SessionStore(store_root if store_root is not None else default_store_root())
    known = (*TASKS, OTHER_TASK)
    for t in tasks or ():
        if t not in known:
            raise ValueError(f"task: unknown task {t!r}; expected one of {', '.join(known)}")
    author_set = {a.strip() for a in authors} if authors else None
    by_session: dict[str, list[Annotation]] = defaultdict(list)
    for a in AnnotationStore(store.root).all_current():
        if author_set is None or a.author in author_set:
            by_session[a.session_id].append(a)
    problems: list[str] = []
    trials: list[Trial] = []
    skipped = 0
    seen: set[str] = set()
    for summary in store.list(include_corrupt=True):
        seen.add(summary.session_id)
        if summary.error is not None:
            problems.append(f"{summary.path}: skipped, unreadable: {summary.error}")
            continue
        task = summary.task if summary.task in TASKS else OTHER_TASK
        if tasks and task not in tasks:
            continue
        if tags and not set(tags) <= set(summary.tags):
            continue
        labels = by_session.get(summary.session_id, [])
        if author_set is not None and not labels:
            continue
        try:
            trial = build_trial(store.open(summary.path), labels, problems)
        except (SessionError, OSError, KeyError, ValueError) as e:
            problems.append(f"{summary.path}: skipped: {e}")
            continue
        if trial is None:
            skipped += 1
        else:
            trials.append(trial)
    order = {t: i for i, t in enumerate((*TASKS, OTHER_TASK))}
    trials.sort(key=lambda t: (t.benchmark, order[t.task], t.session_id))
    missing = sorted(set(by_session) - seen)
    if missing:
        problems.append(f"{len(missing)} annotated session(s) not in the store: {', '.join(missing)}")
    main = [t for t in trials if include_benchmark or not t.benchmark]
    bench = [t for t in trials if t.benchmark]
    return Report(
        generated=datetime.now(timezone.utc).isoformat(timespec="seconds"), store=str(store.root),
        filters={"tasks": list(tasks or []), "tags": list(tags or []), "authors": sorted(author_set or []),
                 "include_benchmark": include_benchmark},
        trials=tuple(trials),
        success=success_table("Real trials" + (" and benchmark sessions" if include_benchmark else ""), main),
        failure_modes=failure_breakdown(main),
        benchmark_success=benchmark_table(bench) if bench else None,
        benchmark_failure_modes=failure_breakdown(bench) if bench else None,
        authors=tuple(sorted({a.author for t in trials for a in t.labels})), skipped=skipped,
        problems=tuple(problems),
    )


# ----------------------------------------------------------------------------------------------
# Markdown and CSV
# ----------------------------------------------------------------------------------------------


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}%"


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def markdown_success(table: SuccessTable) -> str:
    head = [table.row_header] + [TASK_LABELS[c] for c in table.columns] + ["Avg."]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + [":---:"] * (len(head) - 1)) + "|"]
    for r in table.rows:
        lines.append("| " + " | ".join([_md_escape(r.label)] + [str(r.cells[c]) for c in table.columns]
                                      + [_pct(r.average)]) + " |")
    return "\n".join(lines)


def markdown_breakdown(b: FailureBreakdown) -> str:
    lines = ["| Failure mode | Trials | Share |", "|:---|---:|---:|"]
    pct = b.percent
    for m in BREAKDOWN_MODES:
        lines.append(f"| {MODE_LABELS[m]} | {b.counts[m]} | {pct[m]:.2f}% |")
    lines.append(f"| **Failed trials** | **{b.failed}** | {'100.00%' if b.failed else '-'} |")
    return "\n".join(lines)


def _verdicts_text(t: Trial) -> str:
    return "; ".join(f"{v.source}: {'success' if v.success else 'failure'}" + (f" ({v.reason})" if v.reason else "")
                     for v in t.verdicts) or "none"


def _labels_text(t: Trial) -> str:
    return "; ".join(f"{a.author}: {'success' if a.success else 'failure'}"
                     + (f" / {a.failure_mode}" if a.failure_mode else "") + (" (outdated)" if a.outdated else "")
                     for a in t.labels) or "none"


def to_markdown(report: Report, charts: dict[str, str] | None = None) -> str:
    """The report as Markdown; ``charts`` maps "success" / "failure_modes" / "benchmark" to image file names."""
    charts = charts or {}
    f = report.filters
    flt = ", ".join(f"{k} = {', '.join(v)}" for k, v in f.items() if isinstance(v, list) and v) or "none"
    out = [
        "# EmboAlign trial report", "",
        f"Store `{report.store}`, generated {report.generated}. Filters: {flt}. "
        f"{len(report.trials)} trial(s); {report.skipped} session(s) neither executed nor labelled are left out.", "",
        "Outcome of a trial: the annotators' labels (each author's newest; with several authors the majority, "
        "a tie counting as a failure), else a human verdict, else the machine verdict of the most trusted source "
        "present (real robot > simulated controller > kinematic sim). Avg. is the mean of the per-task success "
        "rates over the tasks with trials.", "",
        f"## {report.success.title}: success per task", "", markdown_success(report.success), "",
    ]
    if "success" in charts:
        out += [f"![Success per task]({charts['success']})", ""]
    out += [f"## Failure modes over {report.failure_modes.failed} failed trial(s)", "",
            markdown_breakdown(report.failure_modes), ""]
    if "failure_modes" in charts:
        out += [f"![Failure modes]({charts['failure_modes']})", ""]
    if report.benchmark_success is not None:
        out += ["## Benchmark sessions (apart from real trials)", "",
                "Rows per ablation variant come from each session's `benchmark.json` (machine verdicts of the "
                "embedded tabletop); the last row is the sessions' decided outcome.", "",
                markdown_success(report.benchmark_success), ""]
        if "benchmark" in charts:
            out += [f"![Benchmark success per task]({charts['benchmark']})", ""]
        b = report.benchmark_failure_modes
        out += [f"Failure modes over {b.failed} failed benchmark trial(s):", "", markdown_breakdown(b), ""]
    out += ["## Trials", "", "| Session | Task | Outcome | Decided by | Failure mode | Labels | Verdicts (source) |",
            "|:---|:---|:---|:---|:---|:---|:---|"]
    for t in report.trials:
        name = t.session_id + (" (benchmark)" if t.benchmark else "")
        out.append("| " + " | ".join(_md_escape(s) for s in (
            name, TASK_LABELS[t.task], "success" if t.success else "failure", t.decided_by, t.failure_mode or "",
            _labels_text(t), _verdicts_text(t))) + " |")
    if report.problems:
        out += ["", "## Problems", ""] + [f"- {_md_escape(p)}" for p in report.problems]
    return "\n".join(out) + "\n"


def _csv(rows: list[list[Any]]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue().encode("utf-8")


def success_csv(report: Report) -> bytes:
    """Long format: one line per (table, row, task), then an ``avg`` line per row (totals, mean rate)."""
    rows: list[list[Any]] = [["table", "row", "task", "successes", "trials", "success_rate_percent"]]
    for name, table in (("trials", report.success), ("benchmark", report.benchmark_success)):
        if table is None:
            continue
        for r in table.rows:
            for c in table.columns:
                cell = r.cells[c]
                rows.append([name, r.label, c, cell.successes, cell.trials,
                             "" if cell.rate is None else f"{100 * cell.rate:.2f}"])
            rows.append([name, r.label, "avg", r.total.successes, r.total.trials,
                         "" if r.average is None else f"{r.average:.2f}"])
    return _csv(rows)


def failure_modes_csv(report: Report) -> bytes:
    rows: list[list[Any]] = [["table", "failure_mode", "label", "count", "percent", "failed_trials"]]
    for name, b in (("trials", report.failure_modes), ("benchmark", report.benchmark_failure_modes)):
        if b is None:
            continue
        for m in BREAKDOWN_MODES:
            rows.append([name, m, MODE_LABELS[m], b.counts[m], f"{b.percent[m]:.2f}", b.failed])
    return _csv(rows)


def trials_csv(report: Report) -> bytes:
    rows: list[list[Any]] = [["session_id", "task", "tags", "benchmark", "outcome", "decided_by", "failure_mode",
                              "majority", "labels", "notes", "outdated_labels", "machine_verdict", "verdicts",
                              "variants"]]
    for t in report.trials:
        rows.append([
            t.session_id, t.task, ";".join(t.tags), t.benchmark, "success" if t.success else "failure", t.decided_by,
            t.failure_mode or "", "" if t.majority is None else ("success" if t.majority else "failure"),
            _labels_text(t), "; ".join(f"{a.author}: {a.note}" for a in t.labels if a.note),
            ";".join(a.author for a in t.labels if a.outdated),
            "" if t.machine is None else f"{t.machine.source}: {'success' if t.machine.success else 'failure'}",
            _verdicts_text(t), ";".join(f"{k}={'success' if v else 'failure'}" for k, v in t.variants.items()),
        ])
    return _csv(rows)


# ----------------------------------------------------------------------------------------------
# Charts (OpenCV)
# ----------------------------------------------------------------------------------------------

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (40, 40, 40)
_GRID = (225, 225, 225)
_PALETTE = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
            (194, 119, 227), (127, 127, 127))  # BGR


def _put(img: np.ndarray, text: str, x: float, y: float, scale: float = 0.5, color=_INK, thick: int = 1,
         align: str = "left") -> None:
    """Text with its baseline at y; align left / center / right about x."""
    (w, _), _ = cv2.getTextSize(text, _FONT, scale, thick)
    x0 = x - w / 2 if align == "center" else x - w if align == "right" else x
    cv2.putText(img, text, (int(round(x0)), int(round(y))), _FONT, scale, color, thick, cv2.LINE_AA)


def _put_vertical(img: np.ndarray, text: str, x: int, y_center: int, scale: float = 0.5) -> None:
    (w, h), base = cv2.getTextSize(text, _FONT, scale, 1)
    tile = np.full((h + base + 4, w + 4, 3), 255, np.uint8)
    cv2.putText(tile, text, (2, h + 2), _FONT, scale, _INK, 1, cv2.LINE_AA)
    tile = cv2.rotate(tile, cv2.ROTATE_90_COUNTERCLOCKWISE)
    y0 = max(0, y_center - tile.shape[0] // 2)
    x0 = max(0, x)
    img[y0:y0 + tile.shape[0], x0:x0 + tile.shape[1]] = tile[: img.shape[0] - y0, : img.shape[1] - x0]


def success_chart(table: SuccessTable, title: str) -> np.ndarray:
    """Grouped bars: success rate per task (and Avg.), one colour per row, "k/n" under each bar."""
    cats = [*table.columns, "avg"]
    series = list(table.rows)
    bw = 36  # px per bar: room for "100%" above and "10/10" below at the label font
    group = bw * len(series) / 0.8
    left, right, top, bottom = 80, 30, 70, 120
    W, H = max(900, int(left + right + group * len(cats))), 560
    img = np.full((H, W, 3), 255, np.uint8)
    _put(img, title, W / 2, 32, 0.7, thick=2, align="center")
    ph, pw = H - top - bottom, W - left - right
    group = pw / len(cats)
    for p in range(0, 101, 20):
        y = top + ph - ph * p / 100
        cv2.line(img, (left, int(y)), (W - right, int(y)), _GRID, 1)
        _put(img, f"{p}%", left - 8, y + 5, 0.45, align="right")
    cv2.line(img, (left, top), (left, top + ph), _INK, 1)
    cv2.line(img, (left, top + ph), (W - right, top + ph), _INK, 1)
    _put_vertical(img, "success rate", 8, top + ph // 2)
    for i, cat in enumerate(cats):
        gx = left + group * i + (group - bw * len(series)) / 2
        for j, row in enumerate(series):
            if cat == "avg":
                rate, label = row.average, ""
            else:
                cell = row.cells[cat]
                rate, label = (None if cell.rate is None else 100 * cell.rate), str(cell) if cell.trials else ""
            x0 = gx + bw * j
            if rate is not None:
                y0 = top + ph - ph * rate / 100
                cv2.rectangle(img, (int(x0) + 2, int(y0)), (int(x0 + bw) - 2, top + ph), _PALETTE[j % len(_PALETTE)], -1)
                _put(img, f"{rate:.0f}%", x0 + bw / 2, y0 - 5, 0.36, align="center")
            _put(img, label, x0 + bw / 2, top + ph + 16, 0.36, align="center")
        if all((row.average if cat == "avg" else row.cells[cat].rate) is None for row in series):
            _put(img, "no trials", left + group * (i + 0.5), top + ph - 10, 0.4, (150, 150, 150), align="center")
        name = "Avg." if cat == "avg" else TASK_LABELS[cat]
        _put(img, name, left + group * (i + 0.5), top + ph + 40, 0.55, thick=1, align="center")
    _put(img, "task", left + pw / 2, top + ph + 64, 0.5, align="center")
    lx, ly = left, H - 18
    for j, row in enumerate(series):
        cv2.rectangle(img, (int(lx), ly - 11), (int(lx) + 14, ly + 1), _PALETTE[j % len(_PALETTE)], -1)
        _put(img, row.label, lx + 20, ly, 0.45)
        lx += 40 + cv2.getTextSize(row.label, _FONT, 0.45, 1)[0][0]
    return img


def failure_chart(b: FailureBreakdown, title: str) -> np.ndarray:
    """Horizontal bars: share of failed trials per failure mode, "xx.x% (n)" at each bar's end."""
    left, right, top = 230, 130, 70
    W, H = 900, top + 52 * len(BREAKDOWN_MODES) + 62
    img = np.full((H, W, 3), 255, np.uint8)
    _put(img, title, W / 2, 32, 0.7, thick=2, align="center")
    pw = W - left - right
    ph = 52 * len(BREAKDOWN_MODES)
    for p in range(0, 101, 25):
        x = left + pw * p / 100
        cv2.line(img, (int(x), top), (int(x), top + ph), _GRID, 1)
        _put(img, f"{p}%", x, top + ph + 18, 0.45, align="center")
    _put(img, "share of failed trials", left + pw / 2, top + ph + 42, 0.5, align="center")
    cv2.line(img, (left, top), (left, top + ph), _INK, 1)
    pct = b.percent
    for i, m in enumerate(BREAKDOWN_MODES):
        y = top + 52 * i + 10
        _put(img, MODE_LABELS[m], left - 10, y + 22, 0.5, align="right")
        x1 = left + pw * pct[m] / 100
        if b.counts[m]:
            colour = (160, 160, 160) if m == UNLABELLED else _PALETTE[i % len(_PALETTE)]
            cv2.rectangle(img, (left + 1, y), (int(x1), y + 32), colour, -1)
        _put(img, f"{pct[m]:.1f}% ({b.counts[m]})", x1 + 8, y + 22, 0.5)
    if not b.failed:
        _put(img, "no failed trials", left + pw / 2, top + ph / 2, 0.8, (120, 120, 120), 2, align="center")
    return img


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("cv2.imencode failed to write a PNG")
    return buf.tobytes()


# ----------------------------------------------------------------------------------------------
# Writing and the command
# ----------------------------------------------------------------------------------------------


def write_report(report: Report, out_dir: Path | str) -> list[Path]:
    """Write report.md, report.json, success.csv, failure_modes.csv, trials.csv and the PNG charts.

    Returns the paths written. Every file is written atomically.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, bytes] = {
        "success_by_task.png": _png(success_chart(report.success, f"{report.success.title}: success per task")),
        "failure_modes.png": _png(failure_chart(
            report.failure_modes, f"Failure modes over {report.failure_modes.failed} failed trial(s)")),
    }
    charts = {"success": "success_by_task.png", "failure_modes": "failure_modes.png"}
    if report.benchmark_success is not None:
        files["benchmark_by_task.png"] = _png(success_chart(report.benchmark_success,
                                                            "Benchmark sessions: success per task"))
        charts["benchmark"] = "benchmark_by_task.png"
    files["report.md"] = to_markdown(report, charts).encode("utf-8")
    files["report.json"] = (json.dumps(report.to_dict(), indent=1) + "\n").encode("utf-8")
    files["success.csv"] = success_csv(report)
    files["failure_modes.csv"] = failure_modes_csv(report)
    files["trials.csv"] = trials_csv(report)
    paths = []
    for name in ("report.md", "report.json", "success.csv", "failure_modes.csv", "trials.csv",
                 *[n for n in files if n.endswith(".png")]):
        atomic_write_bytes(out / name, files[name])
        paths.append(out / name)
    return paths


def report_cli(store: Path | str | None = None, out: Path | str | None = None, json_out: bool = False,
               tasks: Sequence[str] | None = None, tags: Sequence[str] | None = None,
               authors: Sequence[str] | None = None, include_benchmark: bool = False,
               write: Callable[[str], None] | None = None, write_err: Callable[[str], None] | None = None) -> int:
    """`emboalign-viz report`: build, write (default ``<store>/report``), print; 0 ok, 2 bad arguments.

    With ``json_out`` the last stdout line is the report as one JSON object.
    """
    write = write or (lambda s: sys.stdout.write(s + "\n"))
    write_err = write_err or (lambda s: sys.stderr.write(s + "\n"))
    root = Path(store) if store is not None else default_store_root()
    try:
        report = build_report(root, tasks=tasks, tags=tags, authors=authors, include_benchmark=include_benchmark)
    except ValueError as e:
        write_err(f"emboalign-viz report: {e}")
        return 2
    paths = write_report(report, Path(out) if out is not None else root / "report")
    for p in report.problems:
        write_err(f"warning: {p}")
    write(f"{len(report.trials)} trial(s) from {report.store}")
    write(markdown_success(report.success))
    write(f"failed trials: {report.failure_modes.failed}; " + ", ".join(
        f"{MODE_LABELS[m]} {report.failure_modes.percent[m]:.1f}%" for m in BREAKDOWN_MODES
        if report.failure_modes.counts[m]))
    write("wrote " + ", ".join(str(p) for p in paths))
    if json_out:
        write(json.dumps(report.to_dict(), separators=(",", ":")))
    return 0
