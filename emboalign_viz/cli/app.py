"""`emboalign-viz demo | open | app`: the browser app, served until Ctrl-C."""

from __future__ import annotations

from pathlib import Path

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
    setup = {"data_roots": _data_roots(args.data_root), "sam_checkpoint": args.sam_checkpoint}
    try:
        if args.command == "demo":
            demo(args.task, args.seed, args.host, args.port, args.store, example=args.example, **setup)
        elif args.command == "open":
            open_session(args.session_dir, args.host, args.port, rollout=args.rollout, frame=args.frame, **setup)
        else:
            app(args.store, args.host, args.port, **setup)
    except PortBusy as e:
        raise UsageError(str(e))
    return 0


def _data_roots(paths) -> list[Path]:
    """The --data-root folders, each an existing directory (else a usage error naming it)."""
    out = []
    for p in paths or ():
        if not Path(p).expanduser().is_dir():
            raise UsageError(f"--data-root {p}: no such folder")
        out.append(Path(p).expanduser())
    return out
