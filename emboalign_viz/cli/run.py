"""`emboalign-viz run`: every stage headless on the embedded tabletop, stored as a session."""

from __future__ import annotations

import sys

from emboalign_viz.cli.common import backend_choice_from_args, print_json
from emboalign_viz.runner import config_from_args, format_summary, run_headless


def cmd_run(args) -> int:
    """Run the trial the flags describe, print its summary (and with --json the summary as JSON)."""
    cfg = config_from_args(args)
    summary = run_headless(cfg, store=args.store, program=args.program, rerun=not args.no_rerun,
                           quiet_progress=False, backends=backend_choice_from_args(args))
    sys.stdout.write(format_summary(summary) + "\n")
    if args.json:
        print_json(summary)
    return 0
