"""`emboalign-viz bench tasks | tracking | optimize | rescore | viewer | triage | review | dispatch`: the benchmarks."""

from __future__ import annotations

import contextlib
import re
import sys

from emboalign_viz.bench.tasks import (
    ablation_markdown,
    bench_optimize_cli,
    bench_rescore_cli,
    bench_tasks,
    format_bench_tasks,
)
from emboalign_viz.bench.review import bench_review, format_bench_review
from emboalign_viz.bench.tracking import bench_tracking, format_bench_tracking
from emboalign_viz.bench.triage import bench_triage, format_bench_triage
from emboalign_viz.bench.viewer import bench_viewer
from emboalign_viz.cli.common import UsageError, print_json
from pipeline.core.config import TASKS

_SEED_PART = re.compile(r"^(\d+)(?:-(\d+))?$")


def parse_seeds(text: str) -> tuple[int, ...]:
    """Seeds from `A-B` (inclusive), `A,B,C`, or a mix (`0-4,10`); in the order given, no repeats.

    Raises UsageError naming the bad part (not a non-negative integer, a range that runs backwards,
    a repeated seed, nothing given).
    """
    seeds: list[int] = []
    parts = [p.strip() for p in str(text).split(",")]
    if not any(parts):
        raise UsageError(f"--seeds: expected A-B or a comma-separated list of seeds, got {text!r}")
    for part in parts:
        m = _SEED_PART.match(part)
        if m is None:
            raise UsageError(f"--seeds: {part!r} is not a seed (a non-negative integer) or a range A-B, in {text!r}")
        a = int(m.group(1))
        b = a if m.group(2) is None else int(m.group(2))
        if b < a:
            raise UsageError(f"--seeds: range {part!r} runs backwards (expected A <= B)")
        for s in range(a, b + 1):
            if s in seeds:
                raise UsageError(f"--seeds: seed {s} is given twice in {text!r}")
            seeds.append(s)
    return tuple(seeds)


def parse_tasks(text: str) -> tuple[str, ...]:
    """`all` or a comma-separated subset of the six tasks; UsageError names an unknown one."""
    if text.strip() == "all":
        return TASKS
    tasks = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks:
        raise UsageError(f"--tasks: unknown task(s) {bad}; expected all or a subset of {', '.join(TASKS)}")
    return tasks


def _emit(args, result, fmt) -> int:
    """Print a benchmark's result: one JSON object with --json, else its text."""
    if args.json:
        print_json(result)
    else:
        sys.stdout.write(fmt(result) + "\n")
    return 0


def add_dispatch_parser(bsub) -> None:
    """The `bench dispatch` sub-command's options (registered by `emboalign_viz.cli.main`)."""
    b = bsub.add_parser("dispatch", help="ServoJ stream under load: feedback jitter, stop latency, in-process vs "
                                         "its own process")
    b.add_argument("--seconds", type=float, default=10.0, help="length of the timed stream (default 10)")
    b.add_argument("--stops", type=int, default=8, help="stopped streams per mode (default 8)")
    b.add_argument("--load", type=int, default=None, help="spinning processes (default: one per core)")
    b.add_argument("--browsers", type=int, default=4, help="websocket browsers served by the app (default 4)")
    b.add_argument("--json", action="store_true")


def _bench_dispatch(args) -> int:
    from emboalign_viz.bench.dispatch import bench_dispatch, format_bench_dispatch  # heavy: starts the app

    for name, low in (("seconds", 1.0), ("stops", 1), ("browsers", 0)):
        if getattr(args, name) < low:
            raise UsageError(f"--{name}: expected >= {low}, got {getattr(args, name)}")
    if args.load is not None and args.load < 0:
        raise UsageError(f"--load: expected >= 0, got {args.load}")
    with contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext():
        result = bench_dispatch(seconds=args.seconds, stops=args.stops, load=args.load, browsers=args.browsers,
                                quiet=args.json)
    return _emit(args, result, format_bench_dispatch)


def cmd_bench(args) -> int:
    """Run the benchmark `args.bench` names and print its result (with --json as one JSON object)."""
    if args.bench == "tasks":
        tasks = parse_tasks(args.tasks)
        if args.seeds is not None:
            seeds = parse_seeds(args.seeds)
        else:
            trials = 3 if args.trials is None else args.trials
            if trials < 1:
                raise UsageError(f"--trials: expected >= 1, got {trials}")
            seeds = tuple(range(trials))
        result = bench_tasks(tasks=tasks, seeds=seeds, store=args.store, n_rollouts=args.n,
                             n_frames=args.frames)
        sys.stdout.write(format_bench_tasks(result) + "\n")
        if args.markdown:
            sys.stdout.write("\n" + ablation_markdown(result) + "\n")
        if args.json:
            print_json(result)
        return 0
    if args.bench == "tracking":
        tasks = parse_tasks(args.tasks)
        seeds = parse_seeds(args.seeds)
        for name, low in (("n", 1), ("frames", 2)):
            value = getattr(args, name)
            if value is not None and value < low:
                raise UsageError(f"--{name}: expected >= {low}, got {value}")
        return _emit(args, bench_tracking(tasks=tasks, seeds=seeds, n_rollouts=args.n, n_frames=args.frames),
                     format_bench_tracking)
    if args.bench == "viewer":
        if args.json:  # viser prints its banner to stdout; keep stdout one JSON object
            with contextlib.redirect_stdout(sys.stderr):
                result = bench_viewer(args.n, args.frames, out=False)
            print_json(result)
        else:
            bench_viewer(args.n, args.frames)
        return 0
    if args.bench == "triage":
        return _emit(args, bench_triage(tasks=parse_tasks(args.tasks), seeds=parse_seeds(args.seeds),
                                        bases=args.bases, quiet=args.json), format_bench_triage)
    if args.bench == "review":
        return _emit(args, bench_review(), format_bench_review)
    if args.bench == "dispatch":
        return _bench_dispatch(args)
    if args.bench == "optimize":
        result = bench_optimize_cli(T=args.frames)
    else:
        result = bench_rescore_cli(n=args.n, t=args.frames)
    if args.json:
        print_json(result)
    else:
        for k, v in result.items():
            sys.stdout.write(f"{k:>14}: {v}\n")
    return 0
