"""The sandbox worker: a separate interpreter that runs constraint programs under resource limits.

Started by `_sandbox.Sandbox` as `python -I -c <boot>` with this folder on sys.path; it imports only
the standard library, numpy, `whitelist` and `runtime`. Requests (from the trusted parent) are a
length-prefixed pickle followed by raw float64 bytes (the input arrays, never pickled); replies are
length-prefixed JSON headers followed by raw float64 bytes, so the parent never unpickles anything
this process produced.

Inputs may stay resident between requests (`put`, or `run` with a `put` reference), so that after an
edit only the new program and a reference travel. Resident arrays are views of immutable `bytes`:
numpy cannot make them writeable, so no program can change what a later evaluation reads.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import signal
import struct
import sys
import traceback
import types
from collections import OrderedDict

import numpy as np

import runtime as R  # noqa: E402  (flat import: this folder is on sys.path)

_IN = 0
_ANNOTATIONS = __import__("__future__").annotations.compiler_flag
_OUT = -1  # set in main(): a private duplicate of the stdout pipe


def _read_exact(n: int) -> bytes:
    chunks = []
    while n:
        b = os.read(_IN, min(n, 1 << 20))
        if not b:
            raise EOFError
        chunks.append(b)
        n -= len(b)
    return b"".join(chunks)


def _recv():
    """(message, raw payload bytes)."""
    n, raw = struct.unpack(">II", _read_exact(8))
    msg = pickle.loads(_read_exact(n))
    return msg, (_read_exact(raw) if raw else b"")


def _arrays(raw: bytes, ee_shape, kp_shape):
    """(ee, keypoints) read-only float64 views of `raw` (immutable: they can never become writeable)."""
    ne = int(np.prod(ee_shape, dtype=np.int64))
    nk = int(np.prod(kp_shape, dtype=np.int64))
    if len(raw) != 8 * (ne + nk):
        raise ValueError("malformed input payload")
    ee = np.frombuffer(raw, dtype=np.float64, count=ne).reshape(ee_shape)
    kps = np.frombuffer(raw, dtype=np.float64, count=nk, offset=8 * ne).reshape(kp_shape)
    return ee, kps


class _Resident:
    """Inputs kept between requests, least recently used first out, within a byte budget."""

    def __init__(self, budget: int):
        self.budget = budget
        self.used = 0
        self.items: OrderedDict[str, tuple] = OrderedDict()

    def get(self, key):
        hit = self.items.get(key)
        if hit is not None:
            self.items.move_to_end(key)
            return hit[0], hit[1]
        return None

    def put(self, key, ee, kps, nbytes: int) -> bool:
        self.drop(key)
        if nbytes > self.budget:
            return False
        while self.items and self.used + nbytes > self.budget:
            _, (_, _, n) = self.items.popitem(last=False)
            self.used -= n
        self.items[key] = (ee, kps, nbytes)
        self.used += nbytes
        return True

    def drop(self, key) -> None:
        hit = self.items.pop(key, None)
        if hit is not None:
            self.used -= hit[2]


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


def _send(header: dict, payload: bytes = b"") -> None:
    h = json.dumps(header).encode()
    data = struct.pack(">II", len(h), len(payload)) + h + payload
    view = memoryview(data)
    while view:
        k = os.write(_OUT, view)
        view = view[k:]


def _set_limits(cfg: dict) -> None:
    import resource

    def lim(which, soft, hard=None):
        try:
            resource.setrlimit(which, (soft, soft if hard is None else hard))
        except (ValueError, OSError):
            pass

    vm_kb = 0
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    vm_kb = int(line.split()[1])
    except OSError:
        pass
    lim(resource.RLIMIT_AS, vm_kb * 1024 + int(cfg["memory_mb"]) * (1 << 20))
    lim(resource.RLIMIT_CORE, 0)
    lim(resource.RLIMIT_FSIZE, 0)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    if hasattr(resource, "RLIMIT_NPROC"):
        lim(resource.RLIMIT_NPROC, 0)
    fds = [int(x) for x in os.listdir("/proc/self/fd")] if os.path.isdir("/proc/self/fd") else [0, 1, 2, _OUT]
    lim(resource.RLIMIT_NOFILE, max(fds) + 1)
    sys.setrecursionlimit(int(cfg["max_recursion"]))


def _warm_up() -> None:
    """Import, before the file-descriptor limit, what numpy loads lazily when raising or reducing."""
    probes = (
        lambda: np.zeros(3) + np.zeros(4),
        lambda: np.sum(np.zeros(3), axis=2),
        lambda: np.linalg.inv(np.zeros((2, 2))),
        lambda: np.linalg.norm(np.zeros((2, 2)), ord="fro"),
        lambda: np.median(np.zeros(3)),
        lambda: np.std(np.zeros(3)),
        lambda: np.isclose(np.zeros(3), 1.0),
        lambda: np.float64(1.0) / 0.0,
        lambda: int("x"),
    )
    with np.errstate(all="ignore"):
        for probe in probes:
            try:
                probe()
            except Exception:  # noqa: BLE001
                pass


def _cpu_backstop(seconds: float) -> None:
    """A CPU rlimit just above the parent's deadline, in case the parent cannot kill us."""
    import resource

    used = resource.getrusage(resource.RUSAGE_SELF)
    spent = used.ru_utime + used.ru_stime
    soft = int(math.ceil(spent + seconds * 4 + 2))
    try:
        _, hard = resource.getrlimit(resource.RLIMIT_CPU)
        resource.setrlimit(resource.RLIMIT_CPU, (soft, hard))
    except (ValueError, OSError):
        pass


def _line_of(exc: BaseException) -> int | None:
    line = None
    for frame, lineno in traceback.walk_tb(exc.__traceback__):
        if frame.f_code.co_filename == "<program>":
            line = lineno
    return line


class _Program:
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
                v, err = math.nan, f"{type(exc).__name__}: {exc}{where}"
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
            res = fn(R.Batched(ee), R.Batched(kps))
        except (R.Unbatchable, Exception):  # noqa: BLE001 - any failure: evaluate row by row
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


# Keys (see `_Program._verify_key`) of batched-vs-scalar checks that passed.
_VERIFIED: OrderedDict = OrderedDict()
_STANDARD_NAMES = frozenset({"np", "__builtins__", R.W.GRASP_HELPER})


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


def _load(programs: dict, key: str, spec, grasped_ref: list, cfg: dict) -> bool:
    """Compile and run a program's module level; replies `loaded` or `load_error`."""
    scalar_source, batched_source, mutating = spec
    try:
        _cpu_backstop(cfg["time_limit_s"])
        with np.errstate(all="ignore"):
            programs[key] = _Program(scalar_source, batched_source, mutating, grasped_ref, cfg)
        while len(programs) > cfg["max_programs"]:
            programs.pop(next(iter(programs)))
        _send({"loaded": key})
        return True
    except MemoryError:
        _send({"load_error": f"module-level code ran out of memory (limit {cfg['memory_mb']} MB)"})
    except RecursionError:
        _send({"load_error": "module-level code: recursion too deep"})
    except Exception as exc:  # noqa: BLE001
        line = _line_of(exc)
        _send({"load_error": f"module-level code failed: {type(exc).__name__}: {exc}"
               + (f" (line {line})" if line else "")})
    return False


def _evaluate(prog: _Program, names, ee, kps, grasped, grasped_ref: list, cfg: dict, inputs_key=None) -> None:
    """One reply per constraint (values as raw float64), then `done`."""
    grasped_ref[0] = grasped
    if ee.flags.writeable:  # shared by every constraint that cannot write (see `mutating`)
        ee.flags.writeable = False
    if kps.flags.writeable:
        kps.flags.writeable = False
    _cpu_backstop(cfg["time_limit_s"])
    B = ee.shape[0]
    for j, name in enumerate(names):
        try:
            vals, errs, vec = prog.evaluate(name, ee, kps, inputs_key)
        except MemoryError:
            vals, errs, vec = np.full(B, np.nan), [(0, f"ran out of memory (limit {cfg['memory_mb']} MB)")], False
        except RecursionError:
            vals, errs, vec = np.full(B, np.nan), [(0, "recursion too deep")], False
        except Exception as exc:  # noqa: BLE001 - never let one constraint take the worker down
            vals, errs, vec = np.full(B, np.nan), [(0, f"{type(exc).__name__}: {exc}")], False
        _send(
            {"j": j, "name": name, "error": _summary(name, errs, B), "vectorized": vec},
            np.ascontiguousarray(vals, dtype="<f8").tobytes(),
        )
    _send({"done": True})


def main(cfg: dict) -> None:
    global _OUT
    _OUT = os.dup(1)
    os.dup2(2, 1)  # anything printed by accident goes to stderr, never into the reply pipe
    _warm_up()
    _set_limits(cfg)
    programs: dict[str, _Program] = {}
    resident = _Resident(int(cfg.get("max_resident_mb", 64)) << 20)
    grasped_ref: list = [np.zeros(0, bool)]
    _send({"ready": True, "pid": os.getpid()})
    while True:
        try:
            msg, raw = _recv()
        except EOFError:
            return
        op = msg[0]
        if op == "exit":
            return
        if op == "put":  # ("put", key, ee_shape, kp_shape, drops) + raw
            _, key, ee_shape, kp_shape, drops = msg
            for d in drops:
                resident.drop(d)
            try:
                ee, kps = _arrays(raw, ee_shape, kp_shape)
                stored = resident.put(key, ee, kps, len(raw))
                _send({"put": key, "stored": stored})
            except (MemoryError, ValueError) as exc:
                _send({"put_error": f"{type(exc).__name__}: {exc}"})
            del raw
            continue
        if op == "run":  # ("run", key, load spec | None, names, inputs, grasped, drops) + raw
            _, key, spec, names, inputs, grasped, drops = msg
            for d in drops:
                resident.drop(d)
            if spec is not None and not _load(programs, key, spec, grasped_ref, cfg):
                continue
            prog = programs.get(key)
            if prog is None:
                _send({"missing": key})
                continue
            kind = inputs[0]
            inputs_key = inputs[1] if kind in ("ref", "put") else None
            if kind == "ref":
                got = resident.get(inputs[1])
                if got is None:
                    _send({"missing_inputs": inputs[1]})
                    continue
                ee, kps = got
            else:
                try:
                    ee, kps = _arrays(raw, inputs[-2], inputs[-1])
                    if kind == "put":  # keep them for the next request
                        resident.put(inputs[1], ee, kps, len(raw))
                except (MemoryError, ValueError) as exc:
                    _send({"input_error": f"{type(exc).__name__}: {exc}"})
                    continue
            del raw
            _evaluate(prog, names, ee, kps, grasped, grasped_ref, cfg, inputs_key)
            del ee, kps
            continue
        _send({"unknown": str(op)})


if __name__ == "__main__":  # pragma: no cover - started through the boot line
    main(json.loads(sys.argv[1]))
