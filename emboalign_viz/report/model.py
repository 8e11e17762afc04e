"""The report's data model: trials, success tables and failure breakdowns, and their JSON form.

Everything here is a frozen dataclass; `emboalign_viz.report.build` fills them from a session store,
`emboalign_viz.report.render` and `emboalign_viz.report.charts` draw them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from emboalign_viz.store.annotations import FAILURE_MODE_LABELS, FAILURE_MODES

OTHER_TASK = "other"  # sessions without a sim task (real or imported scenes)
UNLABELLED = "unlabelled"
TASK_LABELS: dict[str, str] = {"stack": "Stack", "press": "Press", "hammer": "Ham.", "place-securely": "Place",
                               "open-lid": "Open", "pour": "Pour", OTHER_TASK: "Other"}
BREAKDOWN_MODES: tuple[str, ...] = (*FAILURE_MODES, UNLABELLED)
MODE_LABELS: dict[str, str] = {**FAILURE_MODE_LABELS, UNLABELLED: "Unlabelled"}
LABELLED_SUCCESS = "success"  # bookmarks of a session its annotators judged a success
BOOKMARK_KEYS: tuple[str, ...] = (*BREAKDOWN_MODES, LABELLED_SUCCESS)
BOOKMARK_KEY_LABELS: dict[str, str] = {**MODE_LABELS, LABELLED_SUCCESS: "None (labelled a success)"}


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
    suggested: str | None = None  # the machine's suggested failure mode (triage), for a failed trial
    suggested_confidence: float | None = None


@dataclass(frozen=True)
class Cell:
    """One table cell: successes out of trials."""

    successes: int
    trials: int

    @property
    def rate(self) -> float | None:
        """Successes / trials, None without trials."""
        return None if self.trials == 0 else self.successes / self.trials

    def __str__(self) -> str:
        return f"{self.successes}/{self.trials}" if self.trials else "-"


@dataclass(frozen=True)
class SuccessRow:
    """One row of a success table: a way of deciding outcomes, one cell per task."""

    label: str
    cells: dict[str, Cell]  # by task column

    @property
    def total(self) -> Cell:
        """The row pooled over all tasks."""
        return Cell(sum(c.successes for c in self.cells.values()), sum(c.trials for c in self.cells.values()))

    @property
    def average(self) -> float | None:
        """Mean of the per-task success rates (percent) over the tasks with trials, as the paper's Avg."""
        rates = [c.rate for c in self.cells.values() if c.rate is not None]
        return None if not rates else 100.0 * sum(rates) / len(rates)


@dataclass(frozen=True)
class SuccessTable:
    """Success per task, one row per way of deciding (or per ablation variant)."""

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
        """Each mode's share of the failed trials, in percent (0 when none failed)."""
        return {m: (100.0 * n / self.failed if self.failed else 0.0) for m, n in self.counts.items()}


@dataclass(frozen=True)
class BookmarkCounts:
    """Bookmarks per failure mode of their session's current human label (docs/annotations.md, "Report").

    Keys are `BOOKMARK_KEYS`: the five modes, ``unlabelled`` (no label, or a failure whose mode
    nobody gave) and ``success`` (the annotators judged the trial a success).
    """

    counts: dict[str, int]  # bookmarks, by BOOKMARK_KEYS
    sessions: dict[str, int]  # sessions with at least one bookmark, by BOOKMARK_KEYS
    by_session: dict[str, int]  # session id -> its bookmarks (counted sessions only)
    left_out: int = 0  # bookmarks of sessions outside the report (filtered out, benchmark, not in the store)

    @property
    def total(self) -> int:
        """Every counted bookmark."""
        return sum(self.counts.values())


@dataclass(frozen=True)
class SuggestionAgreement:
    """The machine's suggested failure modes beside the human labels, over the failed trials."""

    suggested: dict[str, int]  # failed trials per suggested mode (FAILURE_MODES)
    human: dict[str, int]  # failed trials per human-labelled mode (BREAKDOWN_MODES: unlabelled too)
    both: int  # failed trials with a suggestion and a human mode
    agree: int  # ... where the two are the same
    matrix: dict[str, dict[str, int]]  # human mode -> suggested mode -> trials

    @property
    def agreement(self) -> float | None:
        """How often the suggestion matches the human label (None when no trial has both)."""
        return self.agree / self.both if self.both else None


@dataclass(frozen=True)
class Report:
    """The whole report: every trial, the tables and breakdowns, and what was left out."""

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
    bookmarks: BookmarkCounts  # bookmarks of the sessions the main tables cover, per failure mode
    suggestions: SuggestionAgreement | None = None  # machine suggestions vs human labels (main trials)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON of the whole report (what `--json` prints)."""
        return {
            "generated": self.generated, "store": self.store, "filters": self.filters,
            "authors": list(self.authors), "skipped": self.skipped, "problems": list(self.problems),
            "success": _table_dict(self.success), "failure_modes": _breakdown_dict(self.failure_modes),
            "benchmark_success": None if self.benchmark_success is None else _table_dict(self.benchmark_success),
            "benchmark_failure_modes": None if self.benchmark_failure_modes is None
            else _breakdown_dict(self.benchmark_failure_modes),
            "bookmarks": _bookmarks_dict(self.bookmarks),
            "suggestions": None if self.suggestions is None else {
                "suggested": dict(self.suggestions.suggested), "human": dict(self.suggestions.human),
                "both": self.suggestions.both, "agree": self.suggestions.agree,
                "agreement": self.suggestions.agreement, "matrix": self.suggestions.matrix},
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


def _bookmarks_dict(b: BookmarkCounts) -> dict[str, Any]:
    return {"total": b.total, "counts": dict(b.counts), "sessions": dict(b.sessions),
            "by_session": dict(b.by_session), "left_out": b.left_out}


def _trial_dict(t: Trial) -> dict[str, Any]:
    return {
        "session_id": t.session_id, "task": t.task, "tags": list(t.tags), "benchmark": t.benchmark,
        "success": t.success, "decided_by": t.decided_by, "failure_mode": t.failure_mode, "majority": t.majority,
        "labels": [vars(a) for a in t.labels], "machine": None if t.machine is None else vars(t.machine),
        "verdicts": [vars(v) for v in t.verdicts], "variants": dict(t.variants),
        "suggested": t.suggested, "suggested_confidence": t.suggested_confidence,
    }
