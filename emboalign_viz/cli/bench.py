"""`emboalign-viz bench tasks | optimize | rescore | viewer`: the benchmarks."""

from __future__ import annotations

import contextlib
import sys

from emboalign_viz.bench.tasks import bench_optimize_cli, bench_rescore_cli, bench_tasks, format_bench_tasks
from emboalign_viz.bench.viewer import bench_viewer
from emboalign_viz.cli.common import UsageError, print_json
from pipeline.core.config import TASKS


def cmd_bench(args) -> int:
    """Run the benchmark `args.bench` names and print its result (with --json as one JSON object)."""
    if args.bench == "tasks":
        tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
        bad = [t for t in tasks if t not in TASKS]
        if bad:
            raise UsageError(f"--tasks: unknown task(s) {bad}; expected a subset of {', '.join(TASKS)}")
        if args.trials < 1:
            raise UsageError(f"--trials: expected >= 1, got {args.trials}")
        result = bench_tasks(tasks=tasks, trials=args.trials, store=args.store, n_rollouts=args.n,
                             n_frames=args.frames)
        sys.stdout.write(format_bench_tasks(result) + "\n")
        if args.json:
            print_json(result)
        return 0
    if args.bench == "viewer":
        if args.json:  # viser prints its banner to stdout; keep stdout one JSON object
            with contextlib.redirect_stdout(sys.stderr):
                result = bench_viewer(args.n, args.frames, out=False)
            print_json(result)
        else:
            bench_viewer(args.n, args.frames)
        return 0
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
