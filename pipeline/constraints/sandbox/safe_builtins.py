"""The builtins a constraint program sees: the whitelisted ones, and their batched forms.

`scalar_builtins()` is what a program runs with row by row; `batched_builtins()` swaps in the forms
that act per row on `Batched` values (`float`, `int`, `bool`, `round`, `min`, `max`, `pow`). Loaded
flat by the sandbox worker.
"""

from __future__ import annotations

import builtins
import operator

import numpy as np

try:
    from . import whitelist as W
    from .batched import Batched, Unbatchable, bwhere, elementwise, has_batched, plain_only, scalar_of
except ImportError:  # loaded flat by the worker
    import whitelist as W  # type: ignore[no-redef]
    from batched import Batched, Unbatchable, bwhere, elementwise, has_batched, plain_only, scalar_of  # type: ignore[no-redef]


def bfloat(x=0.0):
    """float() per row of a batched value of element size 1."""
    if isinstance(x, Batched):
        return Batched(scalar_of(x, "float").astype(np.float64))
    return builtins.float(x)


def bint(x=0, *args):
    """int() per row (truncating toward zero, as int() does)."""
    if isinstance(x, Batched) and not args:
        v = scalar_of(x, "int")
        return Batched(np.trunc(v).astype(np.int64) if np.issubdtype(v.dtype, np.floating) else v.astype(np.int64))
    return plain_only(builtins.int)(x, *args)


def bbool(x=False):
    """bool() per row."""
    if isinstance(x, Batched):
        return Batched(scalar_of(x, "bool") != 0)
    return builtins.bool(x)


def bround(x, ndigits=None):
    """round() per row (numpy's rounding: halves to even, as Python's)."""
    if isinstance(x, Batched):
        if isinstance(ndigits, Batched):
            raise Unbatchable("batched ndigits")
        return Batched(np.round(x.d, ndigits or 0))
    return plain_only(builtins.round)(x, ndigits)


def _extreme(name: str, better):
    plain = getattr(builtins, name)

    def wrapped(*args, **kwargs):
        if not has_batched(args, kwargs):
            return plain(*args, **kwargs)
        if kwargs:
            raise Unbatchable(f"{name}() with keywords")
        if len(args) == 1:
            (it,) = args
            if isinstance(it, Batched):
                if it.d.ndim != 2:
                    raise Unbatchable(f"{name}() over a batched array of ndim != 1")
                items = list(it)
            else:
                items = list(it)
        else:
            items = list(args)
        if not items:
            raise ValueError(f"{name}() arg is an empty sequence")
        # Python's rule exactly: keep the current one unless the next is strictly better.
        res = items[0]
        for item in items[1:]:
            res = bwhere(better(item, res), item, res)
        return res

    return wrapped


bmin = _extreme("min", operator.lt)
bmax = _extreme("max", operator.gt)


def scalar_builtins() -> dict:
    """The whitelisted builtins, as they are, with True, False and None."""
    return {name: getattr(builtins, name) for name in W.SAFE_BUILTINS} | {
        "True": True, "False": False, "None": None,
    }


def batched_builtins() -> dict:
    """`scalar_builtins` with the batched forms of float, int, bool, round, min, max and pow."""
    out = scalar_builtins()
    out.update(float=bfloat, int=bint, bool=bbool, round=bround, min=bmin, max=bmax, pow=elementwise(builtins.pow))
    return out
