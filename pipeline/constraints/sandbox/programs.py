"""The sandbox worker's programs: compile a program's two forms, evaluate its constraints.

Worker side (loaded flat by `worker.py`, never by the parent). `load` runs a program's module level
into a fresh restricted namespace (`runtime.scalar_globals`) and execs its rewritten batched functions
beside it; `evaluate` runs each constraint on the whole batch in its batched form where that form
exists and agrees with the scalar form on a few rows, and row by row otherwise. Both return their
replies instead of writing them: the request loop owns the pipe.
"""

from __future__ import annotations
import __future__

import errno
import math
import signal
import time
import traceback
import types
from collections import OrderedDict

import numpy as np

# Flat imports: this folder is on the worker's sys.path.
import runtime as R
import whitelist as W
from batched import Batched, Unbatchable
from caps import cap_text

_ANNOTATIONS = __future__.annotations.compiler_flag

# Compiled code of program chunks and batched functions by exact text: code objects are immutable
# and each program execs them into its own fresh namespace, so an edit compiles only what changed.
_CODE: OrderedDict = OrderedDict()


def _code(text: str, filename: str, first_line: int = 1, flags: int = 0):
    key = (filename, first_line, flags, text)
    code = _CODE.get(key)
    if code is None:
        code = compile("\n" * (first_line - 1) + text, filename, "exec", flags=flags, dont_inherit=True)
        _CODE[key] = code
        while len(_CODE) > 1024:
            _CODE.popitem(last=False)
    else:
        _CODE.move_to_end(key)
    return code


class Overrun(BaseException):
    """Raised by the interval timer in the constraint that overran (a BaseException: no handler of the
    worker's own that catches `Exception` takes it for the program's error)."""


_ARMED = [False]


def on_alarm(signum, frame) -> None:
    """SIGALRM handler: a late alarm (the constraint already returned) is ignored."""
    if _ARMED[0]:
        _ARMED[0] = False
        raise Overrun


def _arm(seconds: float) -> None:
    _ARMED[0] = True
    signal.setitimer(signal.ITIMER_REAL, max(seconds, 1e-3))


def _disarm() -> None:
    _ARMED[0] = False
    signal.setitimer(signal.ITIMER_REAL, 0)


def describe(exc: BaseException, cfg: dict) -> str:
    """`Type: message`, capped; a syscall the seccomp filter refused is named as such."""
    text = f"{type(exc).__name__}: {cap_text(exc)}"
    if isinstance(exc, OSError) and exc.errno == errno.EPERM and cfg.get("seccomp_active"):
        text = f"refused by the sandbox's OS layer (seccomp): {text}"
    return text


def _line_of(exc: BaseException) -> int | None:
    line = None
    for frame, lineno in traceback.walk_tb(exc.__traceback__):
        if frame.f_code.co_filename == "<program>":
            line = lineno
    return line


class Program:
    """One loaded program: its namespace as written and its batched functions, with what was verified."""

    def __init__(self, scalar_source, batched_source, mutating, grasped_ref, cfg):
        self.mutating = frozenset(mutating)
        self.grasped_ref = grasped_ref
        self.cfg = cfg
        self.scalar = R.scalar_globals(R.make_grasp_helper(grasped_ref))
        # Annotations stay strings (never evaluated); the parent validated every other statement.
        # The program comes as its whole text or as (first line, text) chunks of top-level statements.
        if isinstance(scalar_source, str):
            exec(compile(scalar_source, "<program>", "exec", flags=_ANNOTATIONS, dont_inherit=True), self.scalar)
        else:
            codes = [_code(text, "<program>", int(first), _ANNOTATIONS) for first, text in scalar_source]
            for code in codes:
                exec(code, self.scalar)
        self.batched = None
        self.vector_ok: dict[str, bool] = {}
        self.verified: set[str] = set()
        try:
            g = R.batched_globals(R.make_grasp_helper(grasped_ref))
            for k, v in self.scalar.items():
                if k not in g and not callable(v):
                    g[k] = v
            parts = [batched_source] if isinstance(batched_source, str) else list(batched_source)
            codes = [_code(text, "<batched>") for text in parts]
            for code in codes:
                exec(code, g)
            self.batched = g
        except Exception:  # noqa: BLE001 - a batched form that does not compile just means "loop"
            self.batched = None

    def _scalar_rows(self, name, ee, kps, rows):
        fn = self.scalar[name]
        out = np.full(len(rows), np.nan)
        errs: list[tuple[int, str]] = []
        copy = name in self.mutating
        for i, b in enumerate(rows):
            try:
                v, err = R.check_scalar(fn(ee[b].copy(), kps[b].copy()) if copy else fn(ee[b], kps[b]))
            except RecursionError:
                msg = f"recursion too deep (limit {self.cfg['max_recursion']} frames)"
                errs.extend((int(r), msg) for r in rows[i:])
                break
            except MemoryError:
                msg = f"ran out of memory (limit {self.cfg['memory_mb']} MB)"
                errs.extend((int(r), msg) for r in rows[i:])
                break
            except Exception as exc:  # noqa: BLE001 - untrusted code: every failure is a message
                line = _line_of(exc)
                where = f" (line {line})" if line else ""
                v, err = math.nan, describe(exc, self.cfg) + where
            out[i] = v
            if err is not None:
                errs.append((int(b), err))
        return out, errs

    def _batched_rows(self, name, ee, kps):
        fn = self.batched.get(name) if self.batched else None
        if fn is None:
            return None
        try:
            if name in self.mutating:
                ee, kps = ee.copy(), kps.copy()
            res = fn(Batched(ee), Batched(kps))
        except (Unbatchable, Exception):  # noqa: BLE001 - any failure: evaluate row by row
            return None
        return R.batched_result(res, ee.shape[0])

    def _verify_key(self, name, inputs_key):
        """What the batched-vs-scalar check of `name` depends on, or None when it cannot be cached.

        The check is deterministic given the code of `name` and of every def it can reach (scalar and
        batched forms), the values of the module constants those read (immutable ones only: code that
        could mutate state is never skipped), the grasp mask and the (immutable, resident) inputs.
        """
        if inputs_key is None or self.batched is None:
            return None
        fns: list = []
        consts: list = []
        seen: set[str] = set()
        todo = [name]
        while todo:
            n = todo.pop()
            if n in seen:
                continue
            seen.add(n)
            fn = self.scalar.get(n)
            bfn = self.batched.get(n)
            if not isinstance(fn, types.FunctionType) or fn.__globals__ is not self.scalar:
                return None
            if not isinstance(bfn, types.FunctionType):
                return None
            fns.append((n, fn.__code__, bfn.__code__))
            for ref in _code_names(fn.__code__) | _code_names(bfn.__code__):
                if ref in seen or ref in _STANDARD_NAMES or ref not in self.scalar:
                    continue  # locals, builtins, np and the grasp helper (keyed by the mask below)
                v = self.scalar[ref]
                if isinstance(v, types.FunctionType):
                    todo.append(ref)
                    continue
                seen.add(ref)
                key = _value_key(v)
                if key is None:
                    return None
                consts.append((ref, key))
        g = self.grasped_ref[0]
        return (inputs_key, g.shape, g.tobytes(), self.cfg["verify_rows"], tuple(sorted(fns, key=lambda f: f[0])),
                tuple(sorted(consts)))

    def evaluate(self, name, ee, kps, inputs_key=None):
        """(values (B,), errors [(row, msg)], vectorized)."""
        B = ee.shape[0]
        with np.errstate(all="ignore"):
            vals = None
            if self.vector_ok.get(name, True):
                vkey = self._verify_key(name, inputs_key) if name not in self.verified else None
                vals = self._batched_rows(name, ee, kps)
                if vals is None:
                    self.vector_ok[name] = False
                elif vkey is not None and vkey in _VERIFIED:  # the very same check passed before
                    _VERIFIED.move_to_end(vkey)
                    self.verified.add(name)
                elif name not in self.verified:
                    rows = _verify_rows(B, self.cfg["verify_rows"])
                    ref, ref_errs = self._scalar_rows(name, ee, kps, rows)
                    bad_rows = {r for r, _ in ref_errs}
                    agree = True
                    for r, want in zip(rows, ref.tolist()):
                        got = float(vals[r])
                        if r in bad_rows:  # the scalar form failed there: the batched one must not produce a value
                            agree = agree and not math.isfinite(got)
                        else:  # np.isclose(got, want, rtol=1e-9, atol=1e-12)
                            agree = agree and abs(got - want) <= 1e-12 + 1e-9 * abs(want)
                    if agree:
                        self.verified.add(name)
                        if vkey is not None:
                            _VERIFIED[vkey] = True
                            while len(_VERIFIED) > 4096:
                                _VERIFIED.popitem(last=False)
                    else:
                        self.vector_ok[name] = False
                        vals = None
            if vals is not None:
                bad = ~np.isfinite(vals)
                errs = [(int(b), "returned NaN" if np.isnan(vals[b]) else "returned inf") for b in np.flatnonzero(bad)]
                vals = np.where(bad, np.nan, vals)
                return vals, errs, True
            out, errs = self._scalar_rows(name, ee, kps, np.arange(B))
            return out, errs, False


# Keys (see `Program._verify_key`) of batched-vs-scalar checks that passed.
_VERIFIED: OrderedDict = OrderedDict()
_STANDARD_NAMES = frozenset({"np", "__builtins__", W.GRASP_HELPER})


def _code_names(code) -> frozenset:
    """Global names a code object (and the comprehensions in it) may read."""
    names = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            names |= _code_names(c)
    return frozenset(names)


def _value_key(v):
    """An exact, hashable key of an immutable constant value; None for anything else."""
    t = type(v)
    if v is None or t in (bool, int, str):
        return (t.__name__, v)
    if t is float:
        return ("float", v.hex())  # -0.0 and nan kept apart
    if isinstance(v, np.generic) and v.dtype.kind in "biuf":
        return ("np", v.dtype.str, v.tobytes())
    if t is tuple:
        parts = tuple(_value_key(x) for x in v)
        return None if any(p is None for p in parts) else ("tuple", parts)
    return None


_ROWS: dict[tuple[int, int], list[int]] = {}


def _verify_rows(batch: int, k: int) -> list[int]:
    """`k` rows spread evenly over the batch (first and last included), without repeats."""
    key = (batch, k)
    rows = _ROWS.get(key)
    if rows is None:
        k = max(1, min(k, batch))
        rows = sorted({round(i * (batch - 1) / (k - 1)) if k > 1 else 0 for i in range(k)})
        if len(_ROWS) > 256:
            _ROWS.clear()
        _ROWS[key] = rows
    return rows


def _summary(name: str, errs: list[tuple[int, str]], batch: int) -> str | None:
    if not errs:
        return None
    row, msg = errs[0]
    extra = f" (in {len(errs)} of {batch} rows; first at row {row})" if batch > 1 else ""
    return f"{name}: {msg}{extra}"


def load(programs: dict, key: str, spec, grasped_ref: list, cfg: dict) -> dict:
    """Compile and run a program's module level into `programs[key]`; returns the reply header.

    The reply is `{"loaded": key}`, or `{"load_error": why}` when the module level failed.
    """
    scalar_source, batched_source, mutating = spec
    try:
        with np.errstate(all="ignore"):
            programs[key] = Program(scalar_source, batched_source, mutating, grasped_ref, cfg)
        while len(programs) > cfg["max_programs"]:
            programs.pop(next(iter(programs)))
        return {"loaded": key}
    except MemoryError:
        return {"load_error": f"module-level code ran out of memory (limit {cfg['memory_mb']} MB)"}
    except RecursionError:
        return {"load_error": "module-level code: recursion too deep"}
    except Exception as exc:  # noqa: BLE001
        line = _line_of(exc)
        return {"load_error": f"module-level code failed: {describe(exc, cfg)}" + (f" (line {line})" if line else "")}


def evaluate(prog: Program, names, ee, kps, grasped, grasped_ref: list, cfg: dict, inputs_key=None,
             timing=(math.inf, math.inf)):
    """Evaluate `names` in order, yielding one reply (header, raw float64 values) per constraint, then `done`.

    The replies are sent as they come, so that the parent knows which constraint was running when
    the deadline passed. `timing` is (seconds per constraint, seconds for them all): a constraint over
    its time gets a time-out (the timer interrupts it; the worker goes on), and once the total is
    spent the rest are cut off together with one `budget_out` reply.
    """
    per_s, budget_s = timing
    t0 = time.monotonic()
    grasped_ref[0] = grasped
    if ee.flags.writeable:  # shared by every constraint that cannot write (see `mutating`)
        ee.flags.writeable = False
    if kps.flags.writeable:
        kps.flags.writeable = False
    B = ee.shape[0]
    for j, name in enumerate(names):
        left = budget_s - (time.monotonic() - t0)
        if left <= 0:
            yield {"budget_out": j}, b""  # the last reply of this request (no `done`)
            return
        limit = min(per_s, left)
        timed = math.isfinite(limit)
        timed_out = False
        try:
            try:
                if timed:
                    _arm(limit)
                vals, errs, vec = prog.evaluate(name, ee, kps, inputs_key)
            finally:
                if timed:
                    _disarm()
        except Overrun:
            timed_out = True
            vals, errs, vec = np.full(B, np.nan), [(0, f"timed out after {limit:.3g} s")], False
        except MemoryError:
            vals, errs, vec = np.full(B, np.nan), [(0, f"ran out of memory (limit {cfg['memory_mb']} MB)")], False
        except RecursionError:
            vals, errs, vec = np.full(B, np.nan), [(0, "recursion too deep")], False
        except Exception as exc:  # noqa: BLE001 - never let one constraint take the worker down
            vals, errs, vec = np.full(B, np.nan), [(0, describe(exc, cfg))], False
        error = f"{name}: timed out after {limit:.3g} s" if timed_out else _summary(name, errs, B)
        header = {"j": j, "error": error, "vectorized": vec, "timed_out": timed_out}
        yield header, np.ascontiguousarray(vals, dtype="<f8").tobytes()
    yield {"done": True}, b""
