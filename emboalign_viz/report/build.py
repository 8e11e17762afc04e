"""Building a report from a session store: filter the sessions, decide every trial, tabulate.

Sessions tagged ``benchmark`` are reported apart from real trials (unless asked to count them too).
"""

from __future__ import annotations

from collections import defaultdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

from emboalign_viz.report.model import OTHER_TASK, Report, Trial
from emboalign_viz.report.outcome import build_trial
from emboalign_viz.report.tables import benchmark_table, failure_breakdown, success_table
from emboalign_viz.store.annotations import Annotation, AnnotationStore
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
