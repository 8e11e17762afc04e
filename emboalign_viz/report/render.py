"""The report as text: Markdown (tables, breakdowns, the trials list) and the CSV files."""

from __future__ import annotations

import csv
import io
from typing import Any

from emboalign_viz.report.model import (
    BOOKMARK_KEY_LABELS,
    BOOKMARK_KEYS,
    BREAKDOWN_MODES,
    MODE_LABELS,
    TASK_LABELS,
    BookmarkCounts,
    FailureBreakdown,
    Report,
    SuccessTable,
    Trial,
)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}%"


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def markdown_success(table: SuccessTable) -> str:
    """A success table in Markdown: one column per task, then Avg."""
    head = [table.row_header] + [TASK_LABELS[c] for c in table.columns] + ["Avg."]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + [":---:"] * (len(head) - 1)) + "|"]
    for r in table.rows:
        lines.append("| " + " | ".join([_md_escape(r.label)] + [str(r.cells[c]) for c in table.columns]
                                      + [_pct(r.average)]) + " |")
    return "\n".join(lines)


def markdown_breakdown(b: FailureBreakdown) -> str:
    """A failure breakdown in Markdown: trials and share per mode, then the failed total."""
    lines = ["| Failure mode | Trials | Share |", "|:---|---:|---:|"]
    pct = b.percent
    for m in BREAKDOWN_MODES:
        lines.append(f"| {MODE_LABELS[m]} | {b.counts[m]} | {pct[m]:.2f}% |")
    lines.append(f"| **Failed trials** | **{b.failed}** | {'100.00%' if b.failed else '-'} |")
    return "\n".join(lines)


def markdown_bookmarks(b: BookmarkCounts) -> str:
    """Bookmarks per failure mode of their session's label in Markdown: bookmarks and sessions per mode, then totals."""
    lines = ["| Failure mode of the session's label | Bookmarks | Sessions |", "|:---|---:|---:|"]
    for k in BOOKMARK_KEYS:
        lines.append(f"| {BOOKMARK_KEY_LABELS[k]} | {b.counts[k]} | {b.sessions[k]} |")
    lines.append(f"| **All bookmarks** | **{b.total}** | {sum(b.sessions.values())} |")
    return "\n".join(lines)


def markdown_suggestions(sa) -> list[str]:
    """Machine suggestions beside human labels: the matrix and the agreement."""
    cols = [m for m in sa.matrix[next(iter(sa.matrix))]]
    agree = "–" if sa.agreement is None else f"{sa.agreement * 100:.0f}%"
    out = ["## Machine suggestions and human labels", "",
           "The machine suggestion is triage over the stored stage outputs (never a label: a human label always "
           f"decides). Agreement over the {sa.both} failed trial(s) with both: **{agree}** ({sa.agree} of {sa.both}).", "",
           "| human label \\ suggested | " + " | ".join(MODE_LABELS.get(c, "None") for c in cols) + " |",
           "|:---|" + "---:|" * len(cols)]
    for h in BREAKDOWN_MODES:
        if sum(sa.matrix[h].values()):
            out.append(f"| {MODE_LABELS[h]} | " + " | ".join(str(sa.matrix[h][c]) for c in cols) + " |")
    return out + [""]


def _verdicts_text(t: Trial) -> str:
    return "; ".join(f"{v.source}: {'success' if v.success else 'failure'}" + (f" ({v.reason})" if v.reason else "")
                     for v in t.verdicts) or "none"


def _labels_text(t: Trial) -> str:
    return "; ".join(f"{a.author}: {'success' if a.success else 'failure'}"
                     + (f" / {a.failure_mode}" if a.failure_mode else "") + (" (outdated)" if a.outdated else "")
                     for a in t.labels) or "none"


def to_markdown(report: Report, charts: dict[str, str] | None = None) -> str:
    """The report as Markdown; ``charts`` maps "success" / "failure_modes" / "benchmark" to image file names."""
    charts = charts or {}
    f = report.filters
    flt = ", ".join(f"{k} = {', '.join(v)}" for k, v in f.items() if isinstance(v, list) and v) or "none"
    out = [
        "# EmboAlign trial report", "",
        f"Store `{report.store}`, generated {report.generated}. Filters: {flt}. "
        f"{len(report.trials)} trial(s); {report.skipped} session(s) neither executed nor labelled are left out.", "",
        "Outcome of a trial: the annotators' labels (each author's newest; with several authors the majority, "
        "a tie counting as a failure), else a human verdict, else the machine verdict of the most trusted source "
        "present (real robot > simulated controller > kinematic sim). Avg. is the mean of the per-task success "
        "rates over the tasks with trials.", "",
        f"## {report.success.title}: success per task", "", markdown_success(report.success), "",
    ]
    if "success" in charts:
        out += [f"![Success per task]({charts['success']})", ""]
    out += [f"## Failure modes over {report.failure_modes.failed} failed trial(s)", "",
            markdown_breakdown(report.failure_modes), ""]
    if "failure_modes" in charts:
        out += [f"![Failure modes]({charts['failure_modes']})", ""]
    bm = report.bookmarks
    out += [f"## Bookmarks per failure mode ({bm.total} bookmark(s))", "",
            "Each bookmark counts under the failure mode of its session's current human label (several annotators: "
            "their majority, as above); Unlabelled: no label, or a failure without a mode."
            + (f" {bm.left_out} bookmark(s) of sessions outside this report are not counted." if bm.left_out else ""),
            "", markdown_bookmarks(bm), ""]
    if report.suggestions is not None:
        out += markdown_suggestions(report.suggestions)
    if report.benchmark_success is not None:
        out += ["## Benchmark sessions (apart from real trials)", "",
                "Rows per ablation variant come from each session's `benchmark.json` (machine verdicts of the "
                "embedded tabletop); the last row is the sessions' decided outcome.", "",
                markdown_success(report.benchmark_success), ""]
        if "benchmark" in charts:
            out += [f"![Benchmark success per task]({charts['benchmark']})", ""]
        b = report.benchmark_failure_modes
        out += [f"Failure modes over {b.failed} failed benchmark trial(s):", "", markdown_breakdown(b), ""]
    out += ["## Trials", "", "| Session | Task | Outcome | Decided by | Failure mode | Machine suggestion | Labels | "
            "Verdicts (source) |", "|:---|:---|:---|:---|:---|:---|:---|:---|"]
    for t in report.trials:
        name = t.session_id + (" (benchmark)" if t.benchmark else "")
        out.append("| " + " | ".join(_md_escape(s) for s in (
            name, TASK_LABELS[t.task], "success" if t.success else "failure", t.decided_by, t.failure_mode or "",
            "" if t.suggested is None else f"{t.suggested} ({t.suggested_confidence:.2f})",
            _labels_text(t), _verdicts_text(t))) + " |")
    if report.problems:
        out += ["", "## Problems", ""] + [f"- {_md_escape(p)}" for p in report.problems]
    return "\n".join(out) + "\n"


def _csv(rows: list[list[Any]]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue().encode("utf-8")


def success_csv(report: Report) -> bytes:
    """Long format: one line per (table, row, task), then an ``avg`` line per row (totals, mean rate)."""
    rows: list[list[Any]] = [["table", "row", "task", "successes", "trials", "success_rate_percent"]]
    for name, table in (("trials", report.success), ("benchmark", report.benchmark_success)):
        if table is None:
            continue
        for r in table.rows:
            for c in table.columns:
                cell = r.cells[c]
                rows.append([name, r.label, c, cell.successes, cell.trials,
                             "" if cell.rate is None else f"{100 * cell.rate:.2f}"])
            rows.append([name, r.label, "avg", r.total.successes, r.total.trials,
                         "" if r.average is None else f"{r.average:.2f}"])
    return _csv(rows)


def failure_modes_csv(report: Report) -> bytes:
    """One line per (table, failure mode): count, percent and the failed trials of that table."""
    rows: list[list[Any]] = [["table", "failure_mode", "label", "count", "percent", "failed_trials"]]
    for name, b in (("trials", report.failure_modes), ("benchmark", report.benchmark_failure_modes)):
        if b is None:
            continue
        for m in BREAKDOWN_MODES:
            rows.append([name, m, MODE_LABELS[m], b.counts[m], f"{b.percent[m]:.2f}", b.failed])
    return _csv(rows)


def trials_csv(report: Report) -> bytes:
    """One line per trial: outcome, who decided, labels, notes, verdicts and benchmark variants."""
    rows: list[list[Any]] = [["session_id", "task", "tags", "benchmark", "outcome", "decided_by", "failure_mode",
                              "majority", "labels", "notes", "outdated_labels", "machine_verdict", "verdicts",
                              "variants"]]
    for t in report.trials:
        rows.append([
            t.session_id, t.task, ";".join(t.tags), t.benchmark, "success" if t.success else "failure", t.decided_by,
            t.failure_mode or "", "" if t.majority is None else ("success" if t.majority else "failure"),
            _labels_text(t), "; ".join(f"{a.author}: {a.note}" for a in t.labels if a.note),
            ";".join(a.author for a in t.labels if a.outdated),
            "" if t.machine is None else f"{t.machine.source}: {'success' if t.machine.success else 'failure'}",
            _verdicts_text(t), ";".join(f"{k}={'success' if v else 'failure'}" for k, v in t.variants.items()),
        ])
    return _csv(rows)
