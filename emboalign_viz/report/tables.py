"""Success tables and the failure-mode breakdown over a set of decided trials.

A success table has one column per sim task (plus ``other`` when real or imported scenes are among
the trials) and one row per way of deciding the outcomes; the ablation table of benchmark sessions
has one row per variant found in their ``benchmark.json``, like the paper's "Video vs. Constraints".
"""

from __future__ import annotations

from collections import Counter
from typing import Iterable, Mapping, Sequence

from emboalign_viz.report.model import (
    BOOKMARK_KEYS,
    BREAKDOWN_MODES,
    LABELLED_SUCCESS,
    OTHER_TASK,
    UNLABELLED,
    BookmarkCounts,
    Cell,
    FailureBreakdown,
    SuccessRow,
    SuccessTable,
    Trial,
)
from pipeline.core.config import TASKS

VARIANT_LABELS: dict[str, str] = {"constraints-only": "Constr.-only", "video-only": "Video-only",
                                  "+selection": "+ Selection", "+opt": "+ Opt"}
HEADLINE_ROW = "This tool's trials"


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
    """Failure modes counted over the failed trials (every mode listed, zeros included)."""
    failed = [t for t in trials if not t.success]
    counts = Counter(t.failure_mode for t in failed)
    return FailureBreakdown(len(failed), {m: counts.get(m, 0) for m in BREAKDOWN_MODES})


def bookmark_key(trial: Trial | None) -> str:
    """Where a session's bookmarks are counted: the failure mode of its current human label(s).

    With several annotators their majority decides (a tie is a failure, the mode is the failing
    annotators' majority), as for the trial's outcome; a session judged a success counts under
    ``success``; a session without a label, or a failure nobody gave a mode, under ``unlabelled``.
    """
    if trial is None or not trial.labels:
        return UNLABELLED
    return LABELLED_SUCCESS if trial.success else (trial.failure_mode or UNLABELLED)


def bookmark_breakdown(keys: Mapping[str, str], counts: Mapping[str, int]) -> BookmarkCounts:
    """Count bookmarks per key over the sessions in ``keys`` (session id -> `bookmark_key`).

    ``counts`` is the store's bookmarks per session (`AnnotationStore.bookmark_counts`); those of
    sessions not in ``keys`` are counted as left out.
    """
    per_key: Counter = Counter()
    sessions: Counter = Counter()
    by_session: dict[str, int] = {}
    left_out = 0
    for sid, n in counts.items():
        if sid not in keys:
            left_out += n
            continue
        per_key[keys[sid]] += n
        sessions[keys[sid]] += 1
        by_session[sid] = n
    return BookmarkCounts({k: per_key.get(k, 0) for k in BOOKMARK_KEYS}, {k: sessions.get(k, 0) for k in BOOKMARK_KEYS},
                          dict(sorted(by_session.items())), left_out)
