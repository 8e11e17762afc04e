"""The outcome of one trial: who decides whether a session succeeded, and how it failed.

A trial is one session that was executed (it has a verdict) or labelled by a person (it has an
annotation). Its outcome is decided in this order (docs/annotations.md, "Report"):

1. human annotations (`emboalign_viz.store.annotations`): each author's newest label; with several
   authors the majority, a tie counting as a failure (a trial is a success only when most of its
   annotators say so);
2. else the newest verdict whose source is ``human``;
3. else the machine verdict of the highest-fidelity source present (real robot, then simulated
   controller, then kinematic sim), the newest of that source.

Every verdict is kept with its source. A session tagged ``benchmark`` also carries the results of its
ablation variants when it has ``benchmark.json`` (written by `emboalign-viz bench tasks`).
"""

from __future__ import annotations

from collections import Counter
from typing import Iterable, Sequence

from emboalign_viz.report.model import OTHER_TASK, UNLABELLED, AuthorLabel, Trial, VerdictEntry
from emboalign_viz.store.annotations import Annotation, AnnotationStore, annotation_context
from emboalign_viz.store.schema import SessionError
from emboalign_viz.store.session import Session
from pipeline.core.config import TASKS

BENCHMARK_TAG = "benchmark"
BENCHMARK_FILE = "benchmark.json"
MACHINE_SOURCES: tuple[str, ...] = ("real-robot", "simulated-controller", "kinematic-sim")  # most trusted first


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
