"""The `emboalign-viz` command line: a thin layer over functions the tests call directly."""

from emboalign_viz.cli.main import main

__all__ = ["main"]
