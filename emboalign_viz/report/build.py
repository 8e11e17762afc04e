"""Building a report from a session store: filter the sessions, decide every trial, tabulate.

Sessions tagged ``benchmark`` are reported apart from real trials (unless asked to count them too).
Bookmarks are counted over the sessions the main tables cover, executed or not. Every failed trial
also gets the machine's suggested failure mode (`emboalign_viz.review.triage`), reported apart from the
human labels with how often the two agree.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

from emboalign_viz.report.model import BREAKDOWN_MODES, OTHER_TASK, UNLABELLED, Report, SuggestionAgreement, Trial
from emboalign_viz.report.outcome import BENCHMARK_TAG, build_trial
from emboalign_viz.report.tables import (
    benchmark_table,
    bookmark_breakdown,
    bookmark_key,
    failure_breakdown,
    success_table,
)
from emboalign_viz.review.stored import load_stored
from emboalign_viz.review.triage import TRIAGE_STAGES, triage
from emboalign_viz.store.annotations import FAILURE_MODES, Annotation, AnnotationStore
from emboalign_viz.store.schema import SessionError
from emboalign_viz.store.sessions import SessionStore, default_store_root
from pipeline.core.config import TASKS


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

    Sessions that `SessionStore.list` flags (a manifest that does not open, an observation whose arrays
    disagree, an unreadable recording) are not trials: each is named in ``problems`` and counted nowhere.

    Raises:
        ValueError: an unknown task name in ``tasks``.
        SessionError: the store root is a file, not a directory.
    """
    store = SessionStore(store_root if store_root is not None else default_store_root())
    store.check_root()
    known = (*TASKS, OTHER_TASK)
    for t in tasks or ():
        if t not in known:
            raise ValueError(f"task: unknown task {t!r}; expected one of {', '.join(known)}")
    author_set = {a.strip() for a in authors} if authors else None
    by_session: dict[str, list[Annotation]] = defaultdict(list)
    annotations = AnnotationStore(store.root)
    for a in annotations.all_current():
        if author_set is None or a.author in author_set:
            by_session[a.session_id].append(a)
    bookmark_keys: dict[str, str] = {}  # session id -> where its bookmarks count (sessions the main tables cover)
    problems: list[str] = []
    trials: list[Trial] = []
    skipped = 0
    seen: set[str] = set()
    for summary in store.list(include_corrupt=True):
        seen.add(summary.session_id)
        if summary.error is not None:
            problems.append(f"{summary.path}: skipped, not counted as a trial: {summary.error}")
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
            trials.append(with_suggestion(trial, summary.path, problems))
        if include_benchmark or BENCHMARK_TAG not in summary.tags:
            bookmark_keys[summary.session_id] = bookmark_key(trial)
    order = {t: i for i, t in enumerate((*TASKS, OTHER_TASK))}
    trials.sort(key=lambda t: (t.benchmark, order[t.task], t.session_id))
    missing = sorted(set(by_session) - seen)
    if missing:
        problems.append(f"{len(missing)} annotated session(s) not in the store: {', '.join(missing)}")
    bookmark_counts = annotations.bookmark_counts(sorted(author_set) if author_set is not None else None)
    gone = sorted(set(bookmark_counts) - seen)
    if gone:
        problems.append(f"bookmarks of {len(gone)} session(s) not in the store: {', '.join(gone)}")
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
        bookmarks=bookmark_breakdown(bookmark_keys, bookmark_counts),
        suggestions=suggestion_agreement(main),
    )


def with_suggestion(trial: Trial, path: Path, problems: list[str]) -> Trial:
    """The trial with the machine's suggested failure mode (`emboalign_viz.review.triage`) when it failed."""
    if trial.success:
        return trial
    try:
        tri = triage(load_stored(path, stages=TRIAGE_STAGES))
    except (SessionError, OSError, KeyError, ValueError) as e:
        problems.append(f"{path}: no machine suggestion: {e}")
        return trial
    if tri.mode is None:  # the stage outputs say it succeeded: a human judged otherwise; nothing to suggest
        return trial
    return replace(trial, suggested=tri.mode, suggested_confidence=tri.confidence)


def suggestion_agreement(trials: Sequence[Trial]) -> SuggestionAgreement:
    """Suggested and human failure modes apart, over the failed trials, and how often they agree."""
    failed = [t for t in trials if not t.success]
    suggested = {m: sum(t.suggested == m for t in failed) for m in FAILURE_MODES}
    human_of = {t.session_id: (t.failure_mode if any(a.failure_mode for a in t.labels) else UNLABELLED)
                for t in failed}
    human = {m: sum(h == m for h in human_of.values()) for m in BREAKDOWN_MODES}
    matrix = {h: {m: 0 for m in (*FAILURE_MODES, "none")} for h in BREAKDOWN_MODES}
    both = agree = 0
    for t in failed:
        h = human_of[t.session_id]
        matrix[h][t.suggested or "none"] += 1
        if h != UNLABELLED and t.suggested is not None:
            both += 1
            agree += h == t.suggested
    return SuggestionAgreement(suggested, human, both, agree, matrix)
