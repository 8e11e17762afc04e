"""What every command module of the command line shares: the usage error, JSON output, backend flags."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from pipeline.graph.backends import BackendChoice


class UsageError(Exception):
    """Bad input from the command line: printed without a traceback, exit code 2."""


def print_json(obj) -> None:
    """One JSON object on one stdout line (numpy values and paths included)."""
    sys.stdout.write(json.dumps(obj, default=json_default) + "\n")


def json_default(o):
    """`json.dumps(default=...)` for numpy scalars and arrays and paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def backend_choice_from_args(args) -> BackendChoice:
    """The BackendChoice the flags ask for (UsageError on a bad name)."""
    picked = {k: getattr(args, a) for k, a in (("plausibility", "plausibility"), ("tracking", "tracker"),
                                                ("depth", "depth_backend"), ("video", "video"), ("vlm", "vlm"),
                                                ("grasp", "grasp"), ("device", "device")) if getattr(args, a, None)}
    try:
        return BackendChoice(**picked).validate()
    except ValueError as e:
        raise UsageError(str(e))
