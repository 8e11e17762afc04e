"""EmboAlign Viz: the tool (CLI, sessions, Rerun logging, viser app)."""
