"""Control flow for the batched functions: predicated `if`, masked assignment and masked `return`.

`transform.py` rewrites a function's control flow into calls of these helpers (as `_bx_<name>`, see
`rewrite_helpers`): an `if` whose condition differs between rows runs both branches under a (B,) bool
mask, assignments merge with `np.where`, and `return` records its value for the rows in the mask.
A mask is `True` or `False` when the condition is the same for the whole batch, so the common case
stays plain Python. Loaded flat by the sandbox worker.
"""

from __future__ import annotations

import builtins
import operator

import numpy as np

try:
    from .batched import UNDEF, Batched, Unbatchable, apply, batch_index, contains_batched, lift, operand, scalar_of
except ImportError:  # loaded flat by the worker
    from batched import UNDEF, Batched, Unbatchable, apply, batch_index, contains_batched, lift, operand, scalar_of  # type: ignore[no-redef]


def _truth(x):
    """The condition of an `if`: a Python bool, or a (B,) bool mask for a batched value."""
    if isinstance(x, Batched):
        return scalar_of(x, "truth value") != 0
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
        return np.broadcast_to(lift(x, len(es)), (batch,) + es)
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
        return Batched(scalar_of(x, "not") == 0)
    return not x


def _setitem(mask, target, idx, value):
    """`target[idx] = value` (masked); returns the (possibly promoted) target."""
    if not isinstance(target, Batched) and contains_batched([value]):
        if not isinstance(target, np.ndarray):
            raise Unbatchable("item assignment of a batched value into a non-array")
        v = operand(value)
        target = Batched(np.broadcast_to(target, (v.d.shape[0],) + target.shape).copy())
    if isinstance(target, Batched) and mask is not True:
        if mask is False:
            return target
        key = batch_index(idx)
        cur = Batched(target.d[key])
        target.d[key] = _select(mask, apply(lambda a, b: np.broadcast_to(a, b.shape), value, cur), cur, mask.shape[0]).d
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
    if isinstance(v, Batched) or contains_batched([v]):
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


def rewrite_helpers() -> dict:
    """The `_bx_*` names the batched rewrite (transform.py) emits calls to, bound to the helpers above."""
    return dict(
        _bx_UNDEF=UNDEF, _bx_truth=_truth, _bx_and=_and, _bx_not=_not, _bx_andnot=_andnot, _bx_any=_any,
        _bx_all=_all, _bx_merge=_merge, _bx_return=_return, _bx_finish=_finish, _bx_ifexp=_ifexp,
        _bx_boolop=_boolop, _bx_notop=_notop, _bx_setitem=_setitem, _bx_iop=_iop, _bx_binop=_binop,
        _bx_plain=_plain, _bx_unbatchable=_unbatchable, _bx_unpack=_unpack,
    )
