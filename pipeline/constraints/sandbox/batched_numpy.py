"""The `np` a constraint program sees: whitelisted numpy only, row by row or batched.

`scalar_numpy()` is plain numpy restricted to the whitelist; `batched_numpy()` maps each whitelisted
name to a form that acts per row on `Batched` values (reductions over element axes, elementwise
ufuncs, stacking, norms), or that refuses a batched argument so that the caller loops. Loaded flat
by the sandbox worker.
"""

from __future__ import annotations

import types

import numpy as np

try:
    from . import whitelist as W
    from .batched import (
        Batched,
        Unbatchable,
        apply,
        barray,
        bclip,
        bdot,
        bmatmul,
        bwhere,
        contains_batched,
        elem_ndim,
        elementwise,
        flat_axis_op,
        has_batched,
        operand,
        plain_only,
        reduction,
        shift_axis,
    )
    from .safe_builtins import bround
except ImportError:  # loaded flat by the worker
    import whitelist as W  # type: ignore[no-redef]
    from batched import (
        Batched,
        Unbatchable,
        apply,
        barray,
        bclip,
        bdot,
        bmatmul,
        bwhere,
        contains_batched,
        elem_ndim,
        elementwise,
        flat_axis_op,
        has_batched,
        operand,
        plain_only,
        reduction,
        shift_axis,
    )  # type: ignore[no-redef]
    from safe_builtins import bround  # type: ignore[no-redef]


def bnorm(x, ord=None, axis=None, keepdims=False):
    """np.linalg.norm per row (the 2-norm of each whole element by default)."""
    x = operand(x)
    if not isinstance(x, Batched):
        return np.linalg.norm(x, ord=ord, axis=axis, keepdims=keepdims)
    if contains_batched([ord, axis]):
        raise Unbatchable("batched norm arguments")
    d, e = x.d, x.d.ndim - 1
    if axis is None:
        if ord is None:
            flat = d.reshape(d.shape[0], -1)
            if not np.issubdtype(flat.dtype, np.floating):
                flat = flat.astype(float)
            out = np.sqrt(np.vecdot(flat, flat))
        elif e in (1, 2):
            out = np.linalg.norm(d, ord=ord, axis=1 if e == 1 else (1, 2))
        else:
            raise Unbatchable("norm with ord of a >2-d element")
        if keepdims:
            out = out.reshape(out.shape[:1] + (1,) * e)
        return Batched(out)
    if isinstance(axis, tuple):
        axes = tuple(shift_axis(a, e) for a in axis)
    else:
        axes = shift_axis(axis, e)
    return Batched(np.linalg.norm(d, ord=ord, axis=axes, keepdims=keepdims))


def bcross(a, b, axisa=-1, axisb=-1, axisc=-1, axis=None):
    """np.cross per row, on the last axis only."""
    if not has_batched((a, b)):
        return np.cross(a, b, axisa, axisb, axisc, axis)
    if axis is not None or (axisa, axisb, axisc) != (-1, -1, -1):
        raise Unbatchable("np.cross with axes")
    return apply(np.cross, a, b)


def _join(fn):
    def wrapped(seq, axis=0, **kwargs):
        if not has_batched((seq,), kwargs):
            return fn(seq, axis=axis, **kwargs)
        if kwargs:
            raise Unbatchable(f"{fn.__name__} keywords")
        parts = [operand(p) for p in seq]
        batch = next(p.d.shape[0] for p in parts if isinstance(p, Batched))
        n = max(elem_ndim(p) for p in parts)
        if any(elem_ndim(p) != n for p in parts):
            raise Unbatchable(f"{fn.__name__} of mixed ranks")
        raw = [p.d if isinstance(p, Batched) else np.broadcast_to(np.asarray(p), (batch,) + np.shape(p)) for p in parts]
        if fn is np.stack:
            return Batched(np.stack(raw, axis=shift_axis(axis, n + 1)))
        return Batched(np.concatenate(raw, axis=shift_axis(axis, n)))

    return wrapped


def bhstack(seq):
    """np.hstack per row, of 1-d elements."""
    seq = list(seq)
    if not has_batched((seq,)):
        return np.hstack(seq)
    if all(elem_ndim(operand(p)) == 1 for p in seq):
        return _join(np.concatenate)(seq, axis=0)
    raise Unbatchable("hstack of these shapes")


def bvstack(seq):
    """np.vstack per row, of 1- or 2-d elements."""
    seq = list(seq)
    if not has_batched((seq,)):
        return np.vstack(seq)
    if all(elem_ndim(operand(p)) == 1 for p in seq):
        return _join(np.stack)(seq, axis=0)
    if all(elem_ndim(operand(p)) == 2 for p in seq):
        return _join(np.concatenate)(seq, axis=0)
    raise Unbatchable("vstack of these shapes")


def _like(fn):
    def wrapped(x, *args, **kwargs):
        if isinstance(x, Batched) and not has_batched(args, kwargs):
            return Batched(fn(x.d, *args, **kwargs))
        if has_batched((x,) + args, kwargs):
            raise Unbatchable("batched argument")
        return fn(x, *args, **kwargs)

    return wrapped


def _cast(fn):
    def wrapped(x=0.0, *args):
        if isinstance(x, Batched) and not args:
            return Batched(x.d.astype(fn))
        return plain_only(fn)(x, *args)

    return wrapped


_BATCHED_NUMPY = {
    "array": barray,
    "asarray": barray,
    "dot": bdot,
    "inner": bdot,
    "matmul": bmatmul,
    "cross": bcross,
    "clip": bclip,
    "where": bwhere,
    "concatenate": _join(np.concatenate),
    "stack": _join(np.stack),
    "hstack": bhstack,
    "vstack": bvstack,
    "float64": _cast(np.float64),
    "float32": _cast(np.float32),
    "int64": _cast(np.int64),
    "int32": _cast(np.int32),
    "zeros_like": _like(np.zeros_like),
    "ones_like": _like(np.ones_like),
    "full_like": _like(np.full_like),
    "round": lambda x, decimals=0: bround(x, decimals) if isinstance(x, Batched) else np.round(x, decimals),
    "around": lambda x, decimals=0: bround(x, decimals) if isinstance(x, Batched) else np.around(x, decimals),
}
_REDUCTIONS = "all amax amin any max mean median min prod std sum var".split()
_ARGS = "argmax argmin cumsum".split()
_PLAIN_ONLY = "arange eye full linspace ones zeros reshape sort diff outer trace transpose expand_dims squeeze isclose".split()


def scalar_numpy() -> types.SimpleNamespace:
    """The `np` a program sees when run row by row: whitelisted numpy only."""
    ns = {name: getattr(np, name) for name in W.NUMPY_FUNCTIONS | W.NUMPY_CONSTANTS}
    ns["linalg"] = types.SimpleNamespace(**{name: getattr(np.linalg, name) for name in W.NUMPY_LINALG})
    return types.SimpleNamespace(**ns)


def batched_numpy() -> types.SimpleNamespace:
    """The `np` a program sees in its batched form."""
    ns: dict = {}
    for name in W.NUMPY_FUNCTIONS:
        fn = getattr(np, name)
        if name in _BATCHED_NUMPY:
            ns[name] = _BATCHED_NUMPY[name]
        elif name in _REDUCTIONS:
            ns[name] = reduction(fn)
        elif name in _ARGS:
            ns[name] = flat_axis_op(fn)
        elif name in _PLAIN_ONLY:
            ns[name] = plain_only(fn)
        elif isinstance(fn, np.ufunc):
            ns[name] = elementwise(fn)
        else:
            ns[name] = plain_only(fn)
    for name in W.NUMPY_CONSTANTS:
        ns[name] = getattr(np, name)
    linalg = {name: plain_only(getattr(np.linalg, name)) for name in W.NUMPY_LINALG}
    linalg["norm"] = bnorm
    ns["linalg"] = types.SimpleNamespace(**linalg)
    return types.SimpleNamespace(**ns)
