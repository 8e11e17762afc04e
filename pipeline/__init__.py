"""The EmboAlign method: stages as functions over frozen dataclasses.

This package never imports viser, rerun or emboalign_viz (DESIGN.md section 2).
"""

from pipeline._native import ensure_native_libraries

__version__ = "0.1.0"

ensure_native_libraries()
