"""`emboalign-viz run`: every stage headless, stored as a session; with --session, a stored session continued."""

from __future__ import annotations

import sys

from emboalign_viz.cli.common import UsageError, backend_choice_from_args, print_json
from emboalign_viz.runner import config_from_args, format_summary, run_headless

# Flags that make a new scene: they cannot change a stored session's scene (its observation is fixed).
_SCENE_FLAGS = {"task": "--task", "seed": "--seed", "n": "--n", "frames": "--frames"}
# Parameters a stored session may change: each becomes a config edit (the stages it feeds go stale).
_EDIT_FLAGS = {"eps": "eps", "lam": "lam", "fallback": "fallback", "scope": "scope_mode"}


def cmd_run(args) -> int:
    """Run the trial the flags describe (or continue --session), print its summary (and --json)."""
    if args.session is not None:
        return _continue(args)
    for flag in ("grasp_keypoint", "robot_sim"):
        if getattr(args, flag):
            raise UsageError(f"--{flag.replace('_', '-')} applies to a stored session: add --session DIR")
    cfg = config_from_args(args)
    summary = run_headless(cfg, store=args.store, program=args.program, rerun=not args.no_rerun,
                           quiet_progress=False, backends=backend_choice_from_args(args))
    sys.stdout.write(format_summary(summary) + "\n")
    if args.json:
        print_json(summary)
    return 0


def _continue(args) -> int:
    from emboalign_viz.resume import continue_session  # heavy: the session restore, only with --session

    for attr, flag in _SCENE_FLAGS.items():
        if getattr(args, attr) is not None:
            raise UsageError(f"{flag} makes a new scene; --session continues the stored one, whose scene is fixed "
                             f"(drop {flag}, or run without --session)")
    if args.store is not None:
        raise UsageError("--store names where new sessions go; with --session the session's own folder is used")
    edits = {key: getattr(args, attr) for attr, key in _EDIT_FLAGS.items() if getattr(args, attr) is not None}
    if args.lift_all:
        edits["lift_all"] = True
    if args.use_diagnostics:
        edits["use_diagnostics"] = True
    summary = continue_session(args.session, program=args.program, grasp_keypoint=args.grasp_keypoint,
                               backends=backend_choice_from_args(args), robot_sim=args.robot_sim,
                               rerun=not args.no_rerun, quiet_progress=False, config_edits=edits)
    sys.stdout.write(format_summary(summary) + "\n")
    if args.json:
        print_json(summary)
    return 0
