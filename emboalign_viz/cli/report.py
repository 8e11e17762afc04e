"""`emboalign-viz report`: success tables and the failure-mode breakdown of annotated sessions."""

from __future__ import annotations

from emboalign_viz.report import report_cli
from emboalign_viz.runner import resolve_store


def cmd_report(args) -> int:
    """Write (and print) the report of the store's sessions the filters select."""
    return report_cli(store=resolve_store(args.store), out=args.out, json_out=args.json, tasks=args.task,
                      tags=args.tag, authors=args.author, include_benchmark=args.include_benchmark)
