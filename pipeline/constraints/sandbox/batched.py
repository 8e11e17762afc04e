"""The `Batched` value type: one constraint evaluation per row, run once for the whole batch.

`Batched` wraps an array whose leading axis is the batch (one row per (rollout, timestep)); every
operation acts per row, so scalar-style constraint code (`np.linalg.norm(keypoints[3] - keypoints[1])`)
runs once for the whole batch. Anything it cannot batch raises `Unbatchable`, and the caller falls
back to the per-row loop.

Besides the type, this module holds the broadcasting core the batched numpy functions, builtins and
control-flow helpers are built from (`apply`, `reduction`, `elementwise`, ...) and the numpy functions
the type's own methods need (`bdot`, `bmatmul`, `bclip`, `bwhere`). Loaded flat by the sandbox worker
(its folder is on sys.path): numpy and the standard library only.
"""

from __future__ import annotations

import operator

import numpy as np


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
    """A batch of values: `d` has shape (B, *element_shape).

    Its attributes and methods are the whitelisted ndarray ones (`shape`, `T`, `sum`, `reshape`, ...),
    each acting on every row's element as ndarray's would on one value.
    """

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
        return Batched(self.d[batch_index(idx)])

    def __setitem__(self, idx, value):
        key = batch_index(idx)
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
        return reduction(np.sum)(self, axis, **kw)

    def mean(self, axis=None, **kw):
        return reduction(np.mean)(self, axis, **kw)

    def min(self, axis=None, **kw):
        return reduction(np.min)(self, axis, **kw)

    def max(self, axis=None, **kw):
        return reduction(np.max)(self, axis, **kw)

    def prod(self, axis=None, **kw):
        return reduction(np.prod)(self, axis, **kw)

    def std(self, axis=None, **kw):
        return reduction(np.std)(self, axis, **kw)

    def var(self, axis=None, **kw):
        return reduction(np.var)(self, axis, **kw)

    def any(self, axis=None, **kw):
        return reduction(np.any)(self, axis, **kw)

    def all(self, axis=None, **kw):
        return reduction(np.all)(self, axis, **kw)

    def argmin(self, axis=None):
        return flat_axis_op(np.argmin)(self, axis)

    def argmax(self, axis=None):
        return flat_axis_op(np.argmax)(self, axis)

    def cumsum(self, axis=None):
        return flat_axis_op(np.cumsum)(self, axis)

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
        return Batched(self.d.transpose((0,) + tuple(shift_axis(a, self.ndim) for a in axes)))

    def squeeze(self, axis=None):
        if axis is None:
            axes = tuple(i + 1 for i, s in enumerate(self.d.shape[1:]) if s == 1)
        else:
            axes = tuple(shift_axis(a, self.ndim) for a in (axis if isinstance(axis, tuple) else (axis,)))
        return Batched(np.squeeze(self.d, axis=axes))

    tolist = _fail

    # --- arithmetic
    def _bin(f):  # noqa: N805 - a helper used only in the class body
        def op(self, other):
            return apply(f, self, other)

        def rop(self, other):
            return apply(f, other, self)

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


def batch_index(idx):
    """The raw-array index of an element index: the batch axis is kept whole (a batched index is refused)."""
    if isinstance(idx, Batched) or (isinstance(idx, tuple) and any(isinstance(i, Batched) for i in idx)):
        raise Unbatchable("indexing with a batched index")
    if isinstance(idx, list) and any(isinstance(i, Batched) for i in idx):
        raise Unbatchable("indexing with a batched index")
    if isinstance(idx, tuple):
        return idx if any(i is Ellipsis for i in idx) else (slice(None),) + idx
    if idx is Ellipsis:
        return idx
    return (slice(None), idx)


def elem_ndim(x) -> int:
    """Number of dimensions of one element: a batched value's without the batch axis."""
    return x.d.ndim - 1 if isinstance(x, Batched) else np.ndim(x)


def operand(x):
    """`x`, with a list or tuple holding batched values stacked into one `Batched`."""
    if isinstance(x, (list, tuple)) and contains_batched(x):
        return barray(x)
    return x


def contains_batched(x) -> bool:
    """Whether `x` is batched or a (nested) list or tuple holding a batched value."""
    if isinstance(x, Batched):
        return True
    if isinstance(x, (list, tuple)):
        return any(contains_batched(i) for i in x)
    return False


def lift(x, n: int):
    """Raw array of `x` aligned for broadcasting with batched values of element ndim `n`."""
    if isinstance(x, Batched):
        e = x.d.ndim - 1
        if e < n:
            return x.d.reshape(x.d.shape[:1] + (1,) * (n - e) + x.d.shape[1:])
        return x.d
    return x


def _as_target(value, n: int):
    value = operand(value)
    if isinstance(value, Batched):
        return lift(value, n)
    return value


def apply(f, *args):
    """`f` on the raw arrays of `args`, each aligned for broadcasting per row; the result is batched."""
    args = tuple(operand(a) for a in args)
    n = max(elem_ndim(a) for a in args)
    return Batched(f(*(lift(a, n) for a in args)))


def has_batched(args, kwargs=None) -> bool:
    """Whether any positional or keyword argument holds a batched value."""
    return any(contains_batched(a) for a in args) or bool(kwargs and any(contains_batched(v) for v in kwargs.values()))


def shift_axis(axis, ndim: int) -> int:
    """An element axis (of `ndim` dimensions) as an axis of the raw array, past the batch axis."""
    if not isinstance(axis, (int, np.integer)) or isinstance(axis, bool):
        raise Unbatchable("non-integer axis")
    axis = int(axis)
    if not -ndim <= axis < ndim:
        raise Unbatchable("axis out of range")
    return axis + 1 if axis >= 0 else axis


def elementwise(fn):
    """`fn` (a ufunc-like) per row: plain arguments pass through, batched ones broadcast per row."""

    def wrapped(*args, **kwargs):
        if not has_batched(args, kwargs):
            return fn(*args, **kwargs)
        if has_batched((), kwargs):
            raise Unbatchable(f"batched keyword argument to {fn.__name__}")
        return apply(lambda *a: fn(*a, **kwargs), *args)

    return wrapped


def reduction(fn):
    """A numpy reduction per row: axis None reduces each whole element, other axes are element axes."""

    def wrapped(x, axis=None, **kwargs):
        if not isinstance(x, Batched):
            if contains_batched(x):
                x = barray(x)
            else:
                return fn(x, axis=axis, **kwargs)
        if has_batched((), kwargs):
            raise Unbatchable("batched keyword argument")
        e = x.d.ndim - 1
        if axis is None:
            axes = tuple(range(1, e + 1))
        elif isinstance(axis, tuple):
            axes = tuple(shift_axis(a, e) for a in axis)
        else:
            axes = shift_axis(axis, e)
        return Batched(np.asarray(fn(x.d, axis=axes, **kwargs)))

    return wrapped


def flat_axis_op(fn):
    """argmin/argmax/cumsum: axis None means the flattened element."""

    def wrapped(x, axis=None):
        if not isinstance(x, Batched):
            if contains_batched(x):
                x = barray(x)
            else:
                return fn(x, axis=axis)
        if axis is None:
            return Batched(fn(x.d.reshape(x.d.shape[0], -1), axis=1))
        return Batched(fn(x.d, axis=shift_axis(axis, x.d.ndim - 1)))

    return wrapped


def barray(obj, dtype=None):
    """`np.array` where elements may be batched: stacks along the element axes."""
    if not contains_batched(obj):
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
    a, b = operand(a), operand(b)
    if not (isinstance(a, Batched) or isinstance(b, Batched)):
        return np.dot(a, b)
    na, nb = elem_ndim(a), elem_ndim(b)
    if na == 0 or nb == 0:
        return apply(operator.mul, a, b)
    return bmatmul(a, b)


def bmatmul(a, b):
    """np.matmul per row for 1- and 2-d elements."""
    a, b = operand(a), operand(b)
    if not (isinstance(a, Batched) or isinstance(b, Batched)):
        return np.matmul(a, b)
    na, nb = elem_ndim(a), elem_ndim(b)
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


def bclip(x, a_min=None, a_max=None, **kwargs):
    """np.clip per row (a missing bound is no bound)."""
    if not has_batched((x, a_min, a_max), kwargs):
        return np.clip(x, a_min, a_max, **kwargs)
    if kwargs:
        raise Unbatchable("np.clip keywords")
    args = [x, -np.inf if a_min is None else a_min, np.inf if a_max is None else a_max]
    return apply(np.clip, *args)


def bwhere(cond, x=UNDEF, y=UNDEF):
    """np.where per row; the one-argument form only on plain values."""
    if x is UNDEF or y is UNDEF:
        if has_batched((cond,)):
            raise Unbatchable("one-argument np.where")
        return np.where(cond)
    return elementwise(np.where)(cond, x, y)


def plain_only(fn):
    """`fn` on plain values only: a batched argument raises `Unbatchable` (the caller loops instead)."""

    def wrapped(*args, **kwargs):
        if has_batched(args, kwargs):
            raise Unbatchable(f"np.{getattr(fn, '__name__', 'function')} of a batched value")
        return fn(*args, **kwargs)

    return wrapped


def scalar_of(x, what: str):
    """A (B,) raw array from a batched value of element size 1 (like float(ndarray of size 1))."""
    if x.size != 1:
        raise Unbatchable(f"{what}() of a batched array")
    return x.d.reshape(x.d.shape[0])
