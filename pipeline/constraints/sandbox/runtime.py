"""What a compiled program sees at run time, and what its functions' return values must be.

The sandbox worker loads this module flat (its folder is on sys.path, before any untrusted code) and
builds each program's two namespaces from it: `scalar_globals` for the program as written, run row
by row, and `batched_globals` for its rewritten functions (see `transform.py`), which take `Batched`
inputs (see `batched.py`). The pieces live beside it: `safe_builtins.py`, `batched_numpy.py`,
`predication.py` (the control-flow helpers of the rewrite). It depends on numpy and the whitelist only.
"""

from __future__ import annotations

import builtins
import math

import numpy as np

try:
    from . import whitelist as W
    from .batched import Batched, Unbatchable
    from .batched_numpy import batched_numpy, scalar_numpy
    from .predication import rewrite_helpers
    from .safe_builtins import batched_builtins, scalar_builtins
except ImportError:  # loaded flat by the worker
    import whitelist as W  # type: ignore[no-redef]
    from batched import Batched, Unbatchable  # type: ignore[no-redef]
    from batched_numpy import batched_numpy, scalar_numpy  # type: ignore[no-redef]
    from predication import rewrite_helpers  # type: ignore[no-redef]
    from safe_builtins import batched_builtins, scalar_builtins  # type: ignore[no-redef]


def make_grasp_helper(grasped_ref: list):
    """`get_grasping_cost_by_keypoint_idx(i)`: 0 if keypoint i is on the grasped object, else 1."""

    def get_grasping_cost_by_keypoint_idx(i):
        if isinstance(i, Batched):
            raise Unbatchable("batched keypoint index")
        grasped = grasped_ref[0]
        k = builtins.int(i)
        if not -len(grasped) <= k < len(grasped):
            raise IndexError(f"keypoint index {k} out of range for {len(grasped)} keypoints")
        return 0 if grasped[k] else 1

    return get_grasping_cost_by_keypoint_idx


def scalar_globals(grasp_helper) -> dict:
    """The namespace a program's module level and its functions run in, row by row."""
    return {"__builtins__": scalar_builtins(), "np": scalar_numpy(), W.GRASP_HELPER: grasp_helper}


def batched_globals(grasp_helper) -> dict:
    """The namespace of the batched functions: batched builtins and numpy, and the rewrite's helpers."""
    g = {"__builtins__": batched_builtins(), "np": batched_numpy(), W.GRASP_HELPER: grasp_helper}
    g.update(rewrite_helpers())
    return g


def check_scalar(value) -> tuple[float, str | None]:
    """(value, None) for a real finite scalar, else (nan, what is wrong)."""
    if isinstance(value, (builtins.bool, np.bool_)):
        return builtins.float(value), None
    if isinstance(value, (builtins.int, builtins.float, np.integer, np.floating)):
        v = builtins.float(value)
    elif isinstance(value, np.ndarray):
        if value.shape != ():
            return math.nan, f"returned ndarray of shape {value.shape}, expected a float"
        if not (np.issubdtype(value.dtype, np.number) or value.dtype == bool) or np.iscomplexobj(value):
            return math.nan, f"returned a 0-d array of dtype {value.dtype}, expected a float"
        v = builtins.float(value)
    elif value is None:
        return math.nan, "returned None, expected a float"
    else:
        return math.nan, f"returned {type(value).__name__}, expected a float"
    if math.isnan(v):
        return math.nan, "returned NaN"
    if math.isinf(v):
        return math.nan, f"returned {'inf' if v > 0 else '-inf'}"
    return v, None


def batched_result(value, batch: int) -> np.ndarray | None:
    """(B,) float64 from a batched function's return, or None when it is not a batch of scalars."""
    if isinstance(value, Batched):
        d = value.d
        if d.shape != (batch,) or not (np.issubdtype(d.dtype, np.number) or d.dtype == bool) or np.iscomplexobj(d):
            return None
        return d.astype(np.float64)
    v, err = check_scalar(value)
    if err is not None:
        return None
    return np.full(batch, v)
