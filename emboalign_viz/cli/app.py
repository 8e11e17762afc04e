"""`emboalign-viz demo | open | app`: the browser app, served until Ctrl-C."""

from __future__ import annotations

from emboalign_viz.app.launch import PortBusy, app, demo, open_session
from emboalign_viz.cli.common import UsageError
from emboalign_viz.examples import example as failure_example


def cmd_app(args) -> int:
    """Serve a new demo session, a stored session or the session picker, as the command asks."""
    if args.command == "demo" and args.example is not None:
        try:
            failure_example(args.example)
        except ValueError as e:
            raise UsageError(str(e))
    try:
        if args.command == "demo":
            demo(args.task, args.seed, args.host, args.port, args.store, example=args.example)
        elif args.command == "open":
            open_session(args.session_dir, args.host, args.port, rollout=args.rollout, frame=args.frame)
        else:
            app(args.store, args.host, args.port)
    except PortBusy as e:
        raise UsageError(str(e))
    return 0
