"""`emboalign-viz report`: success tables and the failure-mode breakdown over the stored trials.

- ``model.py``: the report's frozen dataclasses and their JSON form;
- ``outcome.py``: how one trial's outcome is decided (annotations, then human, then machine verdicts);
- ``tables.py``: success tables per task and the failure-mode breakdown;
- ``build.py``: `build_report`, from a session store with filters;
- ``render.py`` and ``charts.py``: Markdown and CSV, and the PNG charts (OpenCV);
- ``cli.py``: `write_report` (the report directory) and `report_cli` (the command).

Sessions tagged ``benchmark`` are reported apart from real trials. The files and the rules are
written down in ``docs/annotations.md``.
"""

from emboalign_viz.report.build import build_report
from emboalign_viz.report.cli import report_cli, write_report
from emboalign_viz.report.model import Report, Trial
from emboalign_viz.report.outcome import build_trial
from emboalign_viz.report.render import to_markdown

__all__ = ["Report", "Trial", "build_report", "build_trial", "report_cli", "to_markdown", "write_report"]
