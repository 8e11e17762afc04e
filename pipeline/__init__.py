"""The EmboAlign method: stages as functions over frozen dataclasses.

This package never imports viser, rerun or emboalign_viz. Its folders are the data flow, one package
per stage (see docs/architecture.md).
"""

from pipeline.core.native import ensure_native_libraries

__version__ = "0.1.0"

ensure_native_libraries()
