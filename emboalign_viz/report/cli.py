"""Writing the report directory, and the `emboalign-viz report` command."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Callable, Sequence

from emboalign_viz.report.build import build_report
from emboalign_viz.report.charts import failure_chart, png_bytes, success_chart
from emboalign_viz.report.model import BOOKMARK_KEY_LABELS, BREAKDOWN_MODES, MODE_LABELS, Report
from emboalign_viz.report.render import failure_modes_csv, markdown_success, success_csv, to_markdown, trials_csv
from emboalign_viz.store.atomic import atomic_write_bytes
from emboalign_viz.store.schema import SessionError
from emboalign_viz.store.sessions import default_store_root


def write_report(report: Report, out_dir: Path | str) -> list[Path]:
    """Write report.md, report.json, success.csv, failure_modes.csv, trials.csv and the PNG charts.

    Returns the paths written. Every file is written atomically.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, bytes] = {
        "success_by_task.png": png_bytes(success_chart(report.success, f"{report.success.title}: success per task")),
        "failure_modes.png": png_bytes(failure_chart(
            report.failure_modes, f"Failure modes over {report.failure_modes.failed} failed trial(s)")),
    }
    charts = {"success": "success_by_task.png", "failure_modes": "failure_modes.png"}
    if report.benchmark_success is not None:
        files["benchmark_by_task.png"] = png_bytes(success_chart(report.benchmark_success,
                                                            "Benchmark sessions: success per task"))
        charts["benchmark"] = "benchmark_by_task.png"
    files["report.md"] = to_markdown(report, charts).encode("utf-8")
    files["report.json"] = (json.dumps(report.to_dict(), indent=1) + "\n").encode("utf-8")
    files["success.csv"] = success_csv(report)
    files["failure_modes.csv"] = failure_modes_csv(report)
    files["trials.csv"] = trials_csv(report)
    paths = []
    for name in ("report.md", "report.json", "success.csv", "failure_modes.csv", "trials.csv",
                 *[n for n in files if n.endswith(".png")]):
        atomic_write_bytes(out / name, files[name])
        paths.append(out / name)
    return paths


def report_cli(store: Path | str | None = None, out: Path | str | None = None, json_out: bool = False,
               tasks: Sequence[str] | None = None, tags: Sequence[str] | None = None,
               authors: Sequence[str] | None = None, include_benchmark: bool = False,
               write: Callable[[str], None] | None = None, write_err: Callable[[str], None] | None = None) -> int:
    """`emboalign-viz report`: build, write (default ``<store>/report``), print; 0 ok, 2 bad arguments
    (an unknown task, a store root that is a file).

    With ``json_out`` the last stdout line is the report as one JSON object.
    """
    write = write or (lambda s: sys.stdout.write(s + "\n"))
    write_err = write_err or (lambda s: sys.stderr.write(s + "\n"))
    root = Path(store) if store is not None else default_store_root()
    try:
        report = build_report(root, tasks=tasks, tags=tags, authors=authors, include_benchmark=include_benchmark)
    except (ValueError, SessionError) as e:
        write_err(f"emboalign-viz report: {e}")
        return 2
    paths = write_report(report, Path(out) if out is not None else root / "report")
    for p in report.problems:
        write_err(f"warning: {p}")
    write(f"{len(report.trials)} trial(s) from {report.store}")
    write(markdown_success(report.success))
    write(f"failed trials: {report.failure_modes.failed}; " + ", ".join(
        f"{MODE_LABELS[m]} {report.failure_modes.percent[m]:.1f}%" for m in BREAKDOWN_MODES
        if report.failure_modes.counts[m]))
    write(f"bookmarks: {report.bookmarks.total}" + "".join(
        f"; {BOOKMARK_KEY_LABELS[k]} {n}" for k, n in report.bookmarks.counts.items() if n))
    write("wrote " + ", ".join(str(p) for p in paths))
    if json_out:
        write(json.dumps(report.to_dict(), separators=(",", ":")))
    return 0
