"""EmboAlign Viz: the tool around the pipeline (command line, sessions, Rerun logging, viser app).

Packages: `cli` (the `emboalign-viz` command), `app` (the browser app), `store` (sessions and
annotations on disk), `report` (success tables), `bench` (benchmarks). Modules: `runner` (headless
runs stored as sessions), `rerun_log` (Rerun recordings), `progress` (terminal progress lines).
The tool imports `pipeline`; `pipeline` never imports the tool.
"""
