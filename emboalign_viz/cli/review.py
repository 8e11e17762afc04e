"""`emboalign-viz explain`, `triage` and `diff`: the review of stored sessions, headless."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from emboalign_viz.cli.common import UsageError, print_json
from emboalign_viz.review import explain, load_stored
from emboalign_viz.review.diff import DiffError, diff_trials, format_diff
from emboalign_viz.review.triage import TRIAGE_STAGES, Triage, triage
from emboalign_viz.runner import resolve_store
from emboalign_viz.store import SessionStore
from emboalign_viz.store.records import jsonable
from emboalign_viz.store.schema import SessionError


def explanation_of(stored):
    """`explain` over a loaded session; a UsageError when it has no selection yet."""
    sel = stored.get("selection")
    if sel is None:
        raise UsageError(f"{stored.path}: no selection stored yet: run the pipeline up to selection first")
    opt = stored.get("optimize")
    return explain(sel, stored.get("constraints"), opt.trace if opt is not None else None)


def cmd_explain(args) -> int:
    """Print (or --json) every rollout's counterfactuals, or one rollout's with --rollout."""
    stored = load_stored(args.session, SessionStore(resolve_store(args.store)),
                         stages=("constraints", "selection", "optimize"))
    ex = explanation_of(stored)
    whys = ex.rollouts
    if args.rollout is not None:
        try:
            whys = (ex.rollout(args.rollout),)
        except KeyError as e:
            raise UsageError(f"--rollout: {e.args[0]}")
    if args.json:
        out = jsonable(ex)
        out["rollouts"] = [jsonable(w) for w in whys]
        out["session"] = stored.label
        print_json(out)
        return 0
    w = sys.stdout.write
    acc = "none" if ex.accepted is None else f"rollout {ex.accepted}"
    w(f"{stored.label}: eps {ex.eps:.4g}, accepted {acc}\n")
    for note in ex.notes:
        w(f"  note: {note}\n")
    for r in whys:
        w(f"\nrollout {r.rollout} (rank {r.rank}, {r.status})\n")
        for s in r.sentences:
            w(f"  {s}\n")
        for a in r.actions:
            w(f"  try: {a.label}\n")
    if ex.optimizer is not None and args.rollout is None:
        w("\noptimizer\n")
        for s in ex.optimizer.sentences:
            w(f"  {s}\n")
    return 0


def triage_target(target: str, store_root=None) -> list:
    """Triage of one session directory, or of every session in a store directory: [(id, Triage | error)]."""
    path = Path(target)
    if (path / "manifest.json").is_file() or "@" in target:
        return [(path.name, triage(load_stored(target, stages=TRIAGE_STAGES)))]
    if not path.is_dir():
        raise UsageError(f"{target}: neither a session directory (with manifest.json) nor a store directory")
    out = []
    for summary in SessionStore(path).list(include_corrupt=True):
        if summary.error:
            out.append((summary.session_id, f"unreadable: {summary.error}"))
            continue
        if summary.success:  # the manifest's latest verdict: nothing to triage, nothing to load
            out.append((summary.session_id, Triage(summary.session_id, "success", None, 1.0, (), {},
                                                   "the trial succeeded")))
            continue
        try:
            out.append((summary.session_id, triage(load_stored(summary.path, stages=TRIAGE_STAGES))))
        except (SessionError, OSError, ValueError, KeyError) as e:
            out.append((summary.session_id, f"unreadable: {e}"))
    return out


def cmd_triage(args) -> int:
    """Print (or --json) the suggested failure mode of a session, or of every session of a store."""
    t0 = time.perf_counter()
    results = triage_target(str(args.target))
    wall = time.perf_counter() - t0
    if args.json:
        print_json({"sessions": [{"session": sid, **(jsonable(t) if not isinstance(t, str) else {"error": t})}
                                 for sid, t in results], "wall_s": round(wall, 3)})
        return 0
    w = sys.stdout.write
    for sid, t in results:
        if isinstance(t, str):
            w(f"{sid}: {t}\n")
            continue
        if t.mode is None:
            w(f"{sid}: {t.outcome}: {t.summary}\n")
            continue
        w(f"{sid}: {t.outcome}: suggested {t.mode} (confidence {t.confidence:.2f}; machine suggestion)\n")
        for e in t.evidence[:4]:
            w(f"  [{e.mode} {e.score:.2f}] {e.stage}: {e.text}\n")
    failed = sum(1 for _, t in results if not isinstance(t, str) and t.mode is not None)
    w(f"{len(results)} session(s), {failed} triaged as failed, in {wall:.2f} s\n")
    return 0


def cmd_diff(args) -> int:
    """Compare two sessions, or two selection versions of one (DIR@N); refuses two tasks or scenes."""
    store = SessionStore(resolve_store(args.store))
    stages = ("observation", "constraints", "plausibility", "selection", "retarget", "optimize", "execute")
    a, b = load_stored(args.a, store, stages=stages), load_stored(args.b, store, stages=stages)
    try:
        d = diff_trials(a, b)
    except DiffError as e:
        raise UsageError(str(e))
    if args.json:
        out = jsonable(d)
        out["flipped"] = [r.rollout for r in d.flipped]
        print_json(out)
        return 0
    sys.stdout.write(format_diff(d, all_rollouts=args.all) + "\n")
    return 0
