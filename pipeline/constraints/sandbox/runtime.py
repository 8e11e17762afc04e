"""What a compiled program sees at run time: restricted namespaces and the batched value type.

Imported by the sandbox worker (by file path, before any untrusted code) and by the benchmark; it
depends on numpy and the whitelist only.

`Batched` wraps an array whose leading axis is the batch (one row per (rollout, timestep)); every
operation acts per row, so scalar-style constraint code (`np.linalg.norm(keypoints[3] - keypoints[1])`)
runs once for the whole batch. Anything it cannot batch raises `Unbatchable`, and the caller falls
back to the per-row loop.
"""

from __future__ import annotations

import builtins
import math
import operator
import types

import numpy as np

try:
    from . import whitelist as W
except ImportError:  # loaded flat by the worker
    import whitelist as W  # type: ignore[no-redef]


class Unbatchable(Exception):
    """This operation has no batched form here; evaluate the function row by row instead."""


class _Undef:
    __slots__ = ()

    def __repr__(self) -> str:
        return "<undefined>"


UNDEF = _Undef()


def _fail(*_args, **_kwargs):
    raise Unbatchable("operation on a batched value has no batched form")


class Batched:
    """A batch of values: `d` has shape (B, *element_shape)."""

    __slots__ = ("d",)
    __array_ufunc__ = None  # make numpy defer to our reflected operators
    __hash__ = None  # type: ignore[assignment]

    def __init__(self, d: np.ndarray):
        self.d = d

    # --- conversions numpy or Python would otherwise attempt silently
    def __array__(self, *args, **kwargs):
        raise Unbatchable("a batched value cannot become a plain array")

    __bool__ = __index__ = __int__ = __float__ = __complex__ = __contains__ = _fail

    def __len__(self) -> int:
        if self.d.ndim < 2:
            raise TypeError("len() of unsized object")
        return self.d.shape[1]

    def __iter__(self):
        if self.d.ndim < 2:
            raise TypeError("iteration over a 0-d array")
        for i in range(self.d.shape[1]):
            yield Batched(self.d[:, i])

    # --- indexing
    def __getitem__(self, idx):
        return Batched(self.d[_batch_index(idx)])

    def __setitem__(self, idx, value):
        key = _batch_index(idx)
        target = self.d[key]
        self.d[key] = _as_target(value, target.ndim - 1)

    # --- element shape
    @property
    def shape(self) -> tuple[int, ...]:
        return self.d.shape[1:]

    @property
    def ndim(self) -> int:
        return self.d.ndim - 1

    @property
    def size(self) -> int:
        return int(np.prod(self.d.shape[1:], dtype=np.int64))

    @property
    def T(self) -> "Batched":
        return Batched(self.d.transpose((0,) + tuple(range(self.d.ndim - 1, 0, -1))))

    @property
    def real(self) -> "Batched":
        return Batched(self.d.real)

    @property
    def imag(self) -> "Batched":
        return Batched(self.d.imag)

    # --- methods (the whitelisted ones)
    def sum(self, axis=None, **kw):
        return _reduce(np.sum)(self, axis, **kw)

    def mean(self, axis=None, **kw):
        return _reduce(np.mean)(self, axis, **kw)

    def min(self, axis=None, **kw):
        return _reduce(np.min)(self, axis, **kw)

    def max(self, axis=None, **kw):
        return _reduce(np.max)(self, axis, **kw)

    def prod(self, axis=None, **kw):
        return _reduce(np.prod)(self, axis, **kw)

    def std(self, axis=None, **kw):
        return _reduce(np.std)(self, axis, **kw)

    def var(self, axis=None, **kw):
        return _reduce(np.var)(self, axis, **kw)

    def any(self, axis=None, **kw):
        return _reduce(np.any)(self, axis, **kw)

    def all(self, axis=None, **kw):
        return _reduce(np.all)(self, axis, **kw)

    def argmin(self, axis=None):
        return _arg(np.argmin)(self, axis)

    def argmax(self, axis=None):
        return _arg(np.argmax)(self, axis)

    def cumsum(self, axis=None):
        return _arg(np.cumsum)(self, axis)

    def dot(self, other):
        return bdot(self, other)

    def copy(self):
        return Batched(self.d.copy())

    def reshape(self, *shape):
        if len(shape) == 1 and isinstance(shape[0], (tuple, list)):
            shape = tuple(shape[0])
        return Batched(self.d.reshape((self.d.shape[0],) + tuple(shape)))

    def flatten(self):
        return Batched(self.d.reshape(self.d.shape[0], -1).copy())

    def ravel(self):
        return Batched(self.d.reshape(self.d.shape[0], -1))

    def item(self):
        if self.size != 1:
            raise ValueError("can only convert an array of size 1 to a Python scalar")
        return Batched(self.d.reshape(self.d.shape[0]))

    def astype(self, dtype):
        return Batched(self.d.astype(dtype))

    def clip(self, a_min=None, a_max=None):
        return bclip(self, a_min, a_max)

    def round(self, decimals=0):
        return Batched(np.round(self.d, decimals))

    def transpose(self, *axes):
        if not axes:
            return self.T
        if len(axes) == 1 and isinstance(axes[0], (tuple, list)):
            axes = tuple(axes[0])
        return Batched(self.d.transpose((0,) + tuple(_shift_axis(a, self.ndim) for a in axes)))

    def squeeze(self, axis=None):
        if axis is None:
            axes = tuple(i + 1 for i, s in enumerate(self.d.shape[1:]) if s == 1)
        else:
            axes = tuple(_shift_axis(a, self.ndim) for a in (axis if isinstance(axis, tuple) else (axis,)))
        return Batched(np.squeeze(self.d, axis=axes))

    tolist = _fail

    # --- arithmetic
    def _bin(f):  # noqa: N805 - a helper used only in the class body
        def op(self, other):
            return _apply(f, self, other)

        def rop(self, other):
            return _apply(f, other, self)

        return op, rop

    __add__, __radd__ = _bin(operator.add)
    __sub__, __rsub__ = _bin(operator.sub)
    __mul__, __rmul__ = _bin(operator.mul)
    __truediv__, __rtruediv__ = _bin(operator.truediv)
    __floordiv__, __rfloordiv__ = _bin(operator.floordiv)
    __mod__, __rmod__ = _bin(operator.mod)
    __pow__, __rpow__ = _bin(operator.pow)
    __and__, __rand__ = _bin(operator.and_)
    __or__, __ror__ = _bin(operator.or_)
    __xor__, __rxor__ = _bin(operator.xor)
    __lt__, __gt__ = _bin(operator.lt)
    __le__, __ge__ = _bin(operator.le)
    __eq__, _req = _bin(operator.eq)
    __ne__, _rne = _bin(operator.ne)
    del _bin

    def __matmul__(self, other):
        return bmatmul(self, other)

    def __rmatmul__(self, other):
        return bmatmul(other, self)

    def __neg__(self):
        return Batched(-self.d)

    def __pos__(self):
        return Batched(+self.d)

    def __abs__(self):
        return Batched(np.abs(self.d))

    def __invert__(self):
        return Batched(~self.d)


# `a > b` with `a` plain dispatches to Batched.__lt__(b, a): with operands reflected, `__lt__`'s
# reflected partner computes `other < self`, i.e. `a > b` — correct for the pairs assigned above.


def _batch_index(idx):
    if isinstance(idx, Batched) or (isinstance(idx, tuple) and any(isinstance(i, Batched) for i in idx)):
        raise Unbatchable("indexing with a batched index")
    if isinstance(idx, list) and any(isinstance(i, Batched) for i in idx):
        raise Unbatchable("indexing with a batched index")
    if isinstance(idx, tuple):
        return idx if any(i is Ellipsis for i in idx) else (slice(None),) + idx
    if idx is Ellipsis:
        return idx
    return (slice(None), idx)


def _elem_ndim(x) -> int:
    return x.d.ndim - 1 if isinstance(x, Batched) else np.ndim(x)


def _operand(x):
    if isinstance(x, (list, tuple)) and _contains_batched(x):
        return barray(x)
    return x


def _contains_batched(x) -> bool:
    if isinstance(x, Batched):
        return True
    if isinstance(x, (list, tuple)):
        return any(_contains_batched(i) for i in x)
    return False


def _lift(x, n: int):
    """Raw array of `x` aligned for broadcasting with batched values of element ndim `n`."""
    if isinstance(x, Batched):
        e = x.d.ndim - 1
        if e < n:
            return x.d.reshape(x.d.shape[:1] + (1,) * (n - e) + x.d.shape[1:])
        return x.d
    return x


def _as_target(value, n: int):
    value = _operand(value)
    if isinstance(value, Batched):
        return _lift(value, n)
    return value


def _apply(f, *args):
    args = tuple(_operand(a) for a in args)
    n = max(_elem_ndim(a) for a in args)
    return Batched(f(*(_lift(a, n) for a in args)))


def _has_batched(args, kwargs=None) -> bool:
    return any(_contains_batched(a) for a in args) or bool(kwargs and any(_contains_batched(v) for v in kwargs.values()))


def _shift_axis(axis, ndim: int) -> int:
    if not isinstance(axis, (int, np.integer)) or isinstance(axis, bool):
        raise Unbatchable("non-integer axis")
    axis = int(axis)
    if not -ndim <= axis < ndim:
        raise Unbatchable("axis out of range")
    return axis + 1 if axis >= 0 else axis


def _elementwise(fn):
    def wrapped(*args, **kwargs):
        if not _has_batched(args, kwargs):
            return fn(*args, **kwargs)
        if _has_batched((), kwargs):
            raise Unbatchable(f"batched keyword argument to {fn.__name__}")
        return _apply(lambda *a: fn(*a, **kwargs), *args)

    return wrapped


def _reduce(fn):
    def wrapped(x, axis=None, **kwargs):
        if not isinstance(x, Batched):
            if _contains_batched(x):
                x = barray(x)
            else:
                return fn(x, axis=axis, **kwargs)
        if _has_batched((), kwargs):
            raise Unbatchable("batched keyword argument")
        e = x.d.ndim - 1
        if axis is None:
            axes = tuple(range(1, e + 1))
        elif isinstance(axis, tuple):
            axes = tuple(_shift_axis(a, e) for a in axis)
        else:
            axes = _shift_axis(axis, e)
        return Batched(np.asarray(fn(x.d, axis=axes, **kwargs)))

    return wrapped


def _arg(fn):
    """argmin/argmax/cumsum: axis None means the flattened element."""

    def wrapped(x, axis=None):
        if not isinstance(x, Batched):
            if _contains_batched(x):
                x = barray(x)
            else:
                return fn(x, axis=axis)
        if axis is None:
            return Batched(fn(x.d.reshape(x.d.shape[0], -1), axis=1))
        return Batched(fn(x.d, axis=_shift_axis(axis, x.d.ndim - 1)))

    return wrapped


def barray(obj, dtype=None):
    """`np.array` where elements may be batched: stacks along the element axes."""
    if not _contains_batched(obj):
        return np.array(obj, dtype=dtype)
    if isinstance(obj, Batched):
        return Batched(obj.d.astype(dtype) if dtype is not None else obj.d.copy())
    parts = [barray(o) for o in obj]
    batch = next(p.d.shape[0] for p in parts if isinstance(p, Batched))
    shapes = {p.d.shape[1:] if isinstance(p, Batched) else np.shape(p) for p in parts}
    if len(shapes) != 1:
        raise Unbatchable("ragged np.array of batched values")
    (elem,) = shapes
    cols = [p.d if isinstance(p, Batched) else np.broadcast_to(np.asarray(p), (batch,) + elem) for p in parts]
    out = np.stack(cols, axis=1)
    return Batched(out.astype(dtype) if dtype is not None else out)


def bdot(a, b):
    """np.dot per row for 0-, 1- and 2-d elements (vecdot matches np.dot bit for bit on vectors)."""
    a, b = _operand(a), _operand(b)
    if not (isinstance(a, Batched) or isinstance(b, Batched)):
        return np.dot(a, b)
    na, nb = _elem_ndim(a), _elem_ndim(b)
    if na == 0 or nb == 0:
        return _apply(operator.mul, a, b)
    return bmatmul(a, b)


def bmatmul(a, b):
    a, b = _operand(a), _operand(b)
    if not (isinstance(a, Batched) or isinstance(b, Batched)):
        return np.matmul(a, b)
    na, nb = _elem_ndim(a), _elem_ndim(b)
    A = a.d if isinstance(a, Batched) else np.asarray(a)[None]
    Bm = b.d if isinstance(b, Batched) else np.asarray(b)[None]
    if na == 1 and nb == 1:
        return Batched(np.vecdot(A, Bm))
    if na == 2 and nb == 1:
        return Batched(np.matmul(A, Bm[..., None])[..., 0])
    if na == 1 and nb == 2:
        return Batched(np.matmul(A[..., None, :], Bm)[..., 0, :])
    if na == 2 and nb == 2:
        return Batched(np.matmul(A, Bm))
    raise Unbatchable("dot/matmul of these shapes")


def bnorm(x, ord=None, axis=None, keepdims=False):
    x = _operand(x)
    if not isinstance(x, Batched):
        return np.linalg.norm(x, ord=ord, axis=axis, keepdims=keepdims)
    if _contains_batched([ord, axis]):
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
        axes = tuple(_shift_axis(a, e) for a in axis)
    else:
        axes = _shift_axis(axis, e)
    return Batched(np.linalg.norm(d, ord=ord, axis=axes, keepdims=keepdims))


def bcross(a, b, axisa=-1, axisb=-1, axisc=-1, axis=None):
    if not _has_batched((a, b)):
        return np.cross(a, b, axisa, axisb, axisc, axis)
    if axis is not None or (axisa, axisb, axisc) != (-1, -1, -1):
        raise Unbatchable("np.cross with axes")
    return _apply(np.cross, a, b)


def bclip(x, a_min=None, a_max=None, **kwargs):
    if not _has_batched((x, a_min, a_max), kwargs):
        return np.clip(x, a_min, a_max, **kwargs)
    if kwargs:
        raise Unbatchable("np.clip keywords")
    args = [x, -np.inf if a_min is None else a_min, np.inf if a_max is None else a_max]
    return _apply(np.clip, *args)


def _join(fn):
    def wrapped(seq, axis=0, **kwargs):
        if not _has_batched((seq,), kwargs):
            return fn(seq, axis=axis, **kwargs)
        if kwargs:
            raise Unbatchable(f"{fn.__name__} keywords")
        parts = [_operand(p) for p in seq]
        batch = next(p.d.shape[0] for p in parts if isinstance(p, Batched))
        n = max(_elem_ndim(p) for p in parts)
        if any(_elem_ndim(p) != n for p in parts):
            raise Unbatchable(f"{fn.__name__} of mixed ranks")
        raw = [p.d if isinstance(p, Batched) else np.broadcast_to(np.asarray(p), (batch,) + np.shape(p)) for p in parts]
        if fn is np.stack:
            return Batched(np.stack(raw, axis=_shift_axis(axis, n + 1)))
        return Batched(np.concatenate(raw, axis=_shift_axis(axis, n)))

    return wrapped


def bhstack(seq):
    seq = list(seq)
    if not _has_batched((seq,)):
        return np.hstack(seq)
    if all(_elem_ndim(_operand(p)) == 1 for p in seq):
        return _join(np.concatenate)(seq, axis=0)
    raise Unbatchable("hstack of these shapes")


def bvstack(seq):
    seq = list(seq)
    if not _has_batched((seq,)):
        return np.vstack(seq)
    if all(_elem_ndim(_operand(p)) == 1 for p in seq):
        return _join(np.stack)(seq, axis=0)
    if all(_elem_ndim(_operand(p)) == 2 for p in seq):
        return _join(np.concatenate)(seq, axis=0)
    raise Unbatchable("vstack of these shapes")


def bwhere(cond, x=UNDEF, y=UNDEF):
    if x is UNDEF or y is UNDEF:
        if _has_batched((cond,)):
            raise Unbatchable("one-argument np.where")
        return np.where(cond)
    return _elementwise(np.where)(cond, x, y)


def _plain_only(fn):
    def wrapped(*args, **kwargs):
        if _has_batched(args, kwargs):
            raise Unbatchable(f"np.{getattr(fn, '__name__', 'function')} of a batched value")
        return fn(*args, **kwargs)

    return wrapped


def _like(fn):
    def wrapped(x, *args, **kwargs):
        if isinstance(x, Batched) and not _has_batched(args, kwargs):
            return Batched(fn(x.d, *args, **kwargs))
        if _has_batched((x,) + args, kwargs):
            raise Unbatchable("batched argument")
        return fn(x, *args, **kwargs)

    return wrapped


def _cast(fn):
    def wrapped(x=0.0, *args):
        if isinstance(x, Batched) and not args:
            return Batched(x.d.astype(fn))
        return _plain_only(fn)(x, *args)

    return wrapped


# ----------------------------------------------------------------------------------------------
# Builtins, scalar and batched
# ----------------------------------------------------------------------------------------------


def _scalar_of(x, what: str):
    """A (B,) raw array from a batched value of element size 1 (like float(ndarray of size 1))."""
    if x.size != 1:
        raise Unbatchable(f"{what}() of a batched array")
    return x.d.reshape(x.d.shape[0])


def bfloat(x=0.0):
    if isinstance(x, Batched):
        return Batched(_scalar_of(x, "float").astype(np.float64))
    return builtins.float(x)


def bint(x=0, *args):
    if isinstance(x, Batched) and not args:
        v = _scalar_of(x, "int")
        return Batched(np.trunc(v).astype(np.int64) if np.issubdtype(v.dtype, np.floating) else v.astype(np.int64))
    return _plain_only(builtins.int)(x, *args)


def bbool(x=False):
    if isinstance(x, Batched):
        return Batched(_scalar_of(x, "bool") != 0)
    return builtins.bool(x)


def bround(x, ndigits=None):
    if isinstance(x, Batched):
        if isinstance(ndigits, Batched):
            raise Unbatchable("batched ndigits")
        return Batched(np.round(x.d, ndigits or 0))
    return _plain_only(builtins.round)(x, ndigits)


def _extreme(name: str, better):
    plain = getattr(builtins, name)

    def wrapped(*args, **kwargs):
        if not _has_batched(args, kwargs):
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


def _safe_builtins() -> dict:
    return {name: getattr(builtins, name) for name in W.SAFE_BUILTINS} | {
        "True": True, "False": False, "None": None,
    }


def _batched_builtins() -> dict:
    out = _safe_builtins()
    out.update(float=bfloat, int=bint, bool=bbool, round=bround, min=bmin, max=bmax, pow=_elementwise(builtins.pow))
    return out


# ----------------------------------------------------------------------------------------------
# numpy namespaces
# ----------------------------------------------------------------------------------------------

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
            ns[name] = _reduce(fn)
        elif name in _ARGS:
            ns[name] = _arg(fn)
        elif name in _PLAIN_ONLY:
            ns[name] = _plain_only(fn)
        elif isinstance(fn, np.ufunc):
            ns[name] = _elementwise(fn)
        else:
            ns[name] = _plain_only(fn)
    for name in W.NUMPY_CONSTANTS:
        ns[name] = getattr(np, name)
    linalg = {name: _plain_only(getattr(np.linalg, name)) for name in W.NUMPY_LINALG}
    linalg["norm"] = bnorm
    ns["linalg"] = types.SimpleNamespace(**linalg)
    return types.SimpleNamespace(**ns)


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
    return {"__builtins__": _safe_builtins(), "np": scalar_numpy(), W.GRASP_HELPER: grasp_helper}


# ----------------------------------------------------------------------------------------------
# Control-flow support for the transformed (batched) functions; see _transform.py
# ----------------------------------------------------------------------------------------------


def _truth(x):
    """The condition of an `if`: a Python bool, or a (B,) bool mask for a batched value."""
    if isinstance(x, Batched):
        return _scalar_of(x, "truth value") != 0
    return builtins.bool(x)


def _and(a, b):
    if a is True:
        return b
    if b is True:
        return a
    if a is False or b is False:
        return False
    return a & b


def _not(m):
    if m is True or m is False:
        return not m
    return ~m


def _andnot(a, b):
    return _and(a, _not(b))


def _any(m) -> bool:
    if m is True or m is False:
        return m
    return builtins.bool(m.any())


def _all(m) -> bool:
    if m is True or m is False:
        return m
    return builtins.bool(m.all())


def _elem_shape(x):
    if isinstance(x, Batched):
        return x.d.shape[1:]
    return np.shape(x)


def _numeric(x) -> bool:
    return isinstance(x, (Batched, np.ndarray, np.generic, builtins.int, builtins.float, builtins.bool))


def _select(mask, new, old, batch: int):
    """Rows in `mask` take `new`, the others keep `old` (same element shape required)."""
    if not (_numeric(new) and _numeric(old)):
        if new is old:
            return old
        raise Unbatchable("merging non-numeric values under a batched condition")
    es = _elem_shape(new)
    if es != _elem_shape(old):
        raise Unbatchable("a variable takes different shapes under a batched condition")
    m = mask.reshape((batch,) + (1,) * len(es))
    nd = new.d if isinstance(new, Batched) else np.asarray(new)
    od = old.d if isinstance(old, Batched) else np.asarray(old)
    return Batched(np.where(m, nd, od))


def _merge(mask, new, old):
    if mask is True or old is UNDEF:
        return new
    if mask is False:
        return old
    return _select(mask, new, old, mask.shape[0])


def _return(mask, done, ret, value):
    """Record `value` as the return of the rows in `mask`; returns (ret, done)."""
    if mask is True:
        return value, True
    if mask is False:
        return ret, done
    if ret is UNDEF:
        if not _numeric(value):
            raise Unbatchable("a non-numeric return under a batched condition")
        d = value.d if isinstance(value, Batched) else np.asarray(value)
        if not isinstance(value, Batched):
            d = np.broadcast_to(d, (mask.shape[0],) + d.shape)
        return Batched(d.copy()), _or(done, mask)
    return _select(mask, value, ret, mask.shape[0]), _or(done, mask)


def _or(a, b):
    if a is True or b is True:
        return True
    if a is False:
        return b
    if b is False:
        return a
    return a | b


def _finish(mask, done, ret):
    """Falling off the end of a function returns None for the rows still running."""
    if done is True:
        return ret
    if done is False:
        return None
    if _all(done):
        return ret
    raise Unbatchable("some rows return None")


def _ifexp(cond, body, orelse):
    c = _truth(cond)
    if c is True:
        return body()
    if c is False:
        return orelse()
    return _select_any(c, body(), orelse())


def _full(x, batch: int, es: tuple[int, ...]) -> np.ndarray:
    if isinstance(x, Batched):
        return np.broadcast_to(_lift(x, len(es)), (batch,) + es)
    return np.broadcast_to(np.asarray(x), (batch,) + es)


def _select_any(mask, a, b):
    """Rows in `mask` take `a`, the others `b`, broadcast to a common element shape."""
    if not (_numeric(a) and _numeric(b)):
        raise Unbatchable("non-numeric conditional expression")
    es = np.broadcast_shapes(_elem_shape(a), _elem_shape(b))
    batch = mask.shape[0]
    m = mask.reshape((batch,) + (1,) * len(es))
    return Batched(np.where(m, _full(a, batch, es), _full(b, batch, es)))


def _boolop(is_and: bool, *thunks):
    """`a and b` / `a or b` with Python's value semantics, per row when batched."""
    value = thunks[0]()
    for thunk in thunks[1:]:
        c = _truth(value)
        if c is True or c is False:
            if c is is_and:
                value = thunk()
            continue
        other = thunk()
        value = _select_any(c, other, value) if is_and else _select_any(c, value, other)
    return value


def _notop(x):
    if isinstance(x, Batched):
        return Batched(_scalar_of(x, "not") == 0)
    return not x


def _setitem(mask, target, idx, value):
    """`target[idx] = value` (masked); returns the (possibly promoted) target."""
    if not isinstance(target, Batched) and _contains_batched([value]):
        if not isinstance(target, np.ndarray):
            raise Unbatchable("item assignment of a batched value into a non-array")
        v = _operand(value)
        target = Batched(np.broadcast_to(target, (v.d.shape[0],) + target.shape).copy())
    if isinstance(target, Batched) and mask is not True:
        if mask is False:
            return target
        key = _batch_index(idx)
        cur = Batched(target.d[key])
        target.d[key] = _select(mask, _apply(lambda a, b: np.broadcast_to(a, b.shape), value, cur), cur, mask.shape[0]).d
        return target
    if mask is not True and mask is not False:
        raise Unbatchable("item assignment into a plain array under a batched condition")
    if mask is False:
        return target
    target[idx] = value
    return target


_INPLACE = {
    "Add": operator.iadd, "Sub": operator.isub, "Mult": operator.imul, "Div": operator.itruediv,
    "FloorDiv": operator.ifloordiv, "Mod": operator.imod, "Pow": operator.ipow, "MatMult": operator.imatmul,
    "BitAnd": operator.iand, "BitOr": operator.ior, "BitXor": operator.ixor,
}
_BINARY = {
    "Add": operator.add, "Sub": operator.sub, "Mult": operator.mul, "Div": operator.truediv,
    "FloorDiv": operator.floordiv, "Mod": operator.mod, "Pow": operator.pow, "MatMult": operator.matmul,
    "BitAnd": operator.and_, "BitOr": operator.or_, "BitXor": operator.xor,
}


def _iop(op: str, x, v):
    """`x op= v`: in place where numpy would be (a batched array element), else rebinding."""
    if isinstance(x, Batched):
        if x.d.ndim > 1 and op != "MatMult":
            res = _BINARY[op](x, v)
            if res.d.shape == x.d.shape and np.can_cast(res.d.dtype, x.d.dtype, "same_kind"):
                x.d[...] = res.d
                return x
            raise Unbatchable("in-place operation that changes shape or type")
        return _BINARY[op](x, v)
    if isinstance(v, Batched) or _contains_batched([v]):
        if isinstance(x, np.ndarray):
            raise Unbatchable("in-place update of a plain array by a batched value")
        return _BINARY[op](x, v)
    return _INPLACE[op](x, v)


def _binop(op: str, x, v):
    return _BINARY[op](x, v)


def _plain(x):
    """A `while` condition: must not depend on the batch."""
    c = _truth(x)
    if c is True or c is False:
        return c
    raise Unbatchable("a while loop under a batched condition")


def _unbatchable(what: str):
    raise Unbatchable(what)


def _unpack(value, n: int):
    items = list(value)
    if len(items) != n:
        raise ValueError(f"expected {n} values to unpack, got {len(items)}")
    return items


def batched_globals(grasp_helper) -> dict:
    g = {"__builtins__": _batched_builtins(), "np": batched_numpy(), W.GRASP_HELPER: grasp_helper}
    g.update(
        _bx_UNDEF=UNDEF, _bx_truth=_truth, _bx_and=_and, _bx_not=_not, _bx_andnot=_andnot, _bx_any=_any,
        _bx_all=_all, _bx_merge=_merge, _bx_return=_return, _bx_finish=_finish, _bx_ifexp=_ifexp,
        _bx_boolop=_boolop, _bx_notop=_notop, _bx_setitem=_setitem, _bx_iop=_iop, _bx_binop=_binop,
        _bx_plain=_plain, _bx_unbatchable=_unbatchable, _bx_unpack=_unpack,
    )
    return g


# ----------------------------------------------------------------------------------------------
# Return values
# ----------------------------------------------------------------------------------------------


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
