"""The EmboAlign method: stages as functions over frozen dataclasses.

This package never imports viser, rerun or emboalign_viz (DESIGN.md section 2).
"""

__version__ = "0.1.0"
