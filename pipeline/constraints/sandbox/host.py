"""The sandbox: evaluates constraint programs in a worker process under resource limits.

Why a process: signal timers only work on the main thread and a memory rlimit would cap the whole
server (DESIGN.md section 4). The worker is a fresh interpreter (`python -I`, minimal environment),
not a fork of a threaded server, and not a multiprocessing child either: those re-import the app's
`__main__` on every respawn and exchange pickles in both directions; here only the trusted parent
sends pickles (the input arrays follow them as raw bytes) and the worker answers with JSON plus raw
float64 bytes.

Resident inputs: `put_inputs` uploads rollouts once (when they are lifted) and returns a handle;
`evaluate_inputs` / `rescore` then send only the program (loaded in the same round trip) and a
reference. The parent keeps the arrays, so a respawned worker (after a time-out or a crash) gets
them again transparently on the next call.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import itertools
import json
import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.core.types import ConstraintProgram

from pipeline.constraints import cost as _cost
from pipeline.constraints import parse as _parse
from pipeline.constraints.sandbox import transform as _transform

_HERE = Path(__file__).resolve().parent
_BOOT = (
    "import sys, json; cfg = json.loads(sys.argv[1]); sys.path[:0] = cfg['path']; "
    "import worker; worker.main(cfg)"
)


@dataclass(frozen=True)
class SandboxConfig:
    """Limits of the sandbox worker."""

    time_limit_s: float = 0.5  # deadline per batch (one round trip); overrun kills the worker
    memory_mb: int = 512  # address space the program may add on top of the worker's baseline
    max_recursion: int = 400  # Python frames
    start_timeout_s: float = 30.0  # how long a (re)started worker may take to come up
    verify_rows: int = 4  # rows on which a batched function is checked against the scalar one
    max_programs: int = 32  # compiled program versions cached in the worker
    max_resident_mb: int = 64  # resident inputs (`put_inputs`) the worker keeps, least recently used out
    worker_stderr: bool = False  # pass the worker's stderr through (debugging)


@dataclass(frozen=True)
class EvalResult:
    """Constraint values of one batch."""

    values: np.ndarray  # (B, C) float64; nan where the constraint failed for that row
    errors: dict[str, str]  # constraint name -> message (compile, run-time, time-out)
    vectorized: bool  # every evaluated constraint ran in its batched form
    names: tuple[str, ...] = ()  # (C,) column names, the program's constraints in order
    per_constraint_vectorized: dict[str, bool] | None = None


_INPUT_IDS = itertools.count(1)


@dataclass(frozen=True, eq=False)
class ResidentInputs:
    """A handle on inputs uploaded once with `Sandbox.put_inputs` (read-only copies kept here).

    `rollouts` and `timesteps` are set when the inputs were given as (N, T, ...) rollouts.
    """

    key: str  # a label (yours, or made up); the wire id below is unique per handle
    ee: np.ndarray  # (B, 3) float64, read-only
    keypoints: np.ndarray  # (B, K, 3) float64, read-only
    rollouts: int | None = None
    timesteps: int | None = None
    wire_id: str = ""

    @property
    def rows(self) -> int:
        return int(self.ee.shape[0])

    @property
    def num_keypoints(self) -> int:
        return int(self.keypoints.shape[1])

    @property
    def nbytes(self) -> int:
        return int(self.ee.nbytes + self.keypoints.nbytes)


@dataclass(frozen=True)
class Rescore:
    """`Sandbox.rescore`: the raw evaluation and Eq. 2 of every rollout."""

    result: EvalResult  # values (N*T, C)
    costs: list  # list[RolloutCost], one per rollout
    mask: np.ndarray  # (T, C) scope mask used


def _grow_pipe(fd: int, size: int = 1 << 20) -> None:
    """Fewer round trips for a batch of a few hundred kB (Linux F_SETPIPE_SZ; a no-op elsewhere)."""
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), size)
    except (ImportError, OSError):
        pass


def _check_shapes(ee: np.ndarray, keypoints: np.ndarray) -> None:
    if ee.ndim != 2 or ee.shape[1] != 3:
        raise ValueError(f"Shape of ee should be (B, 3), got {ee.shape}.")
    if keypoints.ndim != 3 or keypoints.shape[2] != 3 or keypoints.shape[0] != ee.shape[0]:
        raise ValueError(f"Shape of keypoints should be (B, K, 3) with B = {ee.shape[0]}, got {keypoints.shape}.")


class _Died(Exception):
    pass


class _TimedOut(Exception):
    pass


@dataclass
class _Compiled:
    key: str
    names: tuple[str, ...]  # constraints that can run
    errors: dict[str, str]  # constraints that cannot, with why
    program_error: str | None
    # The program text itself, or its top-level statements as (first line, text) chunks that the worker
    # compiles (and caches) one by one; line numbers in messages are the user's either way.
    scalar_source: str | tuple[tuple[int, str], ...]
    batched_source: str | tuple[str, ...]  # the rewritten functions (see transform.py), whole or one def each
    mutating: tuple[str, ...] = ()  # constraints that may write their inputs: they get copies


def compile_program(source: str) -> _Compiled:
    """Validate (again: never trust a ConstraintProgram's own fields) and build both forms."""
    key = hashlib.sha256(source.encode("utf-8", "surrogatepass")).hexdigest()
    program = _parse.parse_program(source)
    mod = _parse.analyze(source)
    errors = {c.name: f"{c.name}: {c.error}" for c in program.constraints if c.error}
    names = tuple(c.name for c in program.constraints if not c.error)
    if program.program_error or mod.tree is None:
        return _Compiled(key, (), errors, program.program_error, "", "")
    mutating = tuple(n for n in names if _parse.may_mutate(mod.functions, n))
    funcs = [s for s in mod.tree.body if isinstance(s, ast.FunctionDef) and not mod.functions[s.name].error]
    try:
        batched = _transform.batched_parts(funcs, [mod.functions[f.name].text for f in funcs])
    except Exception:  # noqa: BLE001 - no batched form: the worker loops
        batched = ()
    scalar = mod.chunks if mod.chunks is not None else source
    return _Compiled(key, names, errors, None, scalar, batched, mutating)


class Sandbox:
    """Evaluates constraint programs in a worker process; a context manager.

    Thread-safe (one batch at a time); usable from any thread. A batch that overruns
    `time_limit_s` kills the worker, names the constraint that was running, and a fresh worker
    finishes the rest.
    """

    def __init__(self, config: SandboxConfig | None = None):
        self.config = config or SandboxConfig()
        self._lock = threading.RLock()
        self._proc: subprocess.Popen | None = None
        self._buf = bytearray()
        self._ready = False
        self._loaded: set[str] = set()
        self._resident: set[str] = set()  # wire ids of inputs the current worker holds
        self._drops: list[str] = []  # wire ids to forget, sent with the next request
        self._compiled: OrderedDict[str, _Compiled] = OrderedDict()
        self._hung: dict[tuple[str, str], str] = {}  # (key, name) -> error of an earlier overrun
        self._closed = False
        self.respawns = 0
        self._spawn()

    # --- lifecycle
    def __enter__(self) -> "Sandbox":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the worker."""
        with self._lock:
            self._closed = True
            self._kill()

    def __del__(self):  # best effort; close() is the API
        try:
            self._kill()
        except Exception:  # noqa: BLE001
            pass

    def _spawn(self) -> None:
        cfg = asdict(self.config) | {"path": [str(_HERE), str(Path(np.__file__).resolve().parents[1])]}
        env = {
            "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
            "OPENBLAS_NUM_THREADS": "1",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "PYTHONDONTWRITEBYTECODE": "1",
        }
        self._proc = subprocess.Popen(
            [sys.executable, "-I", "-c", _BOOT, json.dumps(cfg)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=None if self.config.worker_stderr else subprocess.DEVNULL,
            env=env,
            cwd=str(_HERE),
            start_new_session=True,
        )
        for f in (self._proc.stdin, self._proc.stdout):
            _grow_pipe(f.fileno())
        self._buf = bytearray()
        self._ready = False
        self._loaded = set()
        self._resident = set()
        self._drops = []

    def _kill(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            proc.kill()
        except OSError:
            pass
        for f in (proc.stdin, proc.stdout):
            try:
                if f:
                    f.close()
            except OSError:
                pass
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass

    def _respawn(self) -> None:
        self._kill()
        self.respawns += 1
        self._spawn()

    def _ensure_ready(self) -> None:
        if self._closed:
            raise RuntimeError("Sandbox is closed")
        if self._proc is None or self._proc.poll() is not None:
            self._respawn()
        if not self._ready:
            header, _ = self._recv(time.monotonic() + self.config.start_timeout_s)
            if not header.get("ready"):
                raise RuntimeError(f"sandbox worker did not start: {header}")
            self._ready = True

    # --- wire
    def _send(self, msg, arrays: tuple[np.ndarray, ...] = ()) -> None:
        """A pickled message, then the raw bytes of `arrays` (C-contiguous float64), in one request."""
        data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        raw = sum(a.nbytes for a in arrays)
        try:
            fd = self._proc.stdin.fileno()
            for buf in (struct.pack(">II", len(data), raw) + data, *(memoryview(a).cast("B") for a in arrays)):
                view = memoryview(buf)
                while view:
                    view = view[os.write(fd, view) :]
        except (BrokenPipeError, OSError, ValueError) as exc:
            raise _Died(str(exc)) from exc

    def _recv(self, deadline: float) -> tuple[dict, bytes]:
        fd = self._proc.stdout.fileno()
        while True:
            if len(self._buf) >= 8:
                hn, pn = struct.unpack(">II", self._buf[:8])
                if len(self._buf) >= 8 + hn + pn:
                    header = json.loads(bytes(self._buf[8 : 8 + hn]))
                    payload = bytes(self._buf[8 + hn : 8 + hn + pn])
                    del self._buf[: 8 + hn + pn]
                    if not isinstance(header, dict):
                        raise _Died("malformed reply")
                    return header, payload
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise _TimedOut
            ready, _, _ = select.select([fd], [], [], remaining)
            if not ready:
                raise _TimedOut
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                code = self._proc.wait(timeout=5)
                raise _Died(f"exit code {code}" if code >= 0 else f"killed by signal {-code}")
            self._buf += chunk

    # --- programs
    def _compiled_for(self, program: ConstraintProgram) -> _Compiled:
        key = hashlib.sha256(program.source.encode("utf-8", "surrogatepass")).hexdigest()
        comp = self._compiled.get(key)
        if comp is None:
            comp = compile_program(program.source)
            self._compiled[key] = comp
            while len(self._compiled) > 64:
                self._compiled.popitem(last=False)
        else:
            self._compiled.move_to_end(key)
        return comp

    # --- inputs
    def put_inputs(self, ee: np.ndarray, keypoints: np.ndarray, *, key: str | None = None) -> ResidentInputs:
        """Upload inputs once and keep them in the worker; returns the handle to evaluate them by.

        Args:
            ee: (B, 3) end-effector positions, or (N, T, 3) for N rollouts of T timesteps.
            keypoints: (B, K, 3), or (N, T, K, 3).
            key: A label for the handle (any string; it need not be unique).

        The handle holds read-only copies, so later changes to the caller's arrays do not leak in, and
        a respawned worker is sent them again on the next call. Inputs over `max_resident_mb` are
        sent with every call instead. Call `release_inputs` when the rollouts are gone (the worker
        also drops the least recently used ones when over budget).
        """
        ee = np.asarray(ee, dtype=np.float64)
        keypoints = np.asarray(keypoints, dtype=np.float64)
        rollouts = timesteps = None
        if ee.ndim == 3 and keypoints.ndim == 4:
            if keypoints.shape[:2] != ee.shape[:2]:
                raise ValueError(f"Shapes of ee {ee.shape} and keypoints {keypoints.shape} disagree on (N, T).")
            rollouts, timesteps = int(ee.shape[0]), int(ee.shape[1])
            ee = ee.reshape(-1, ee.shape[-1])
            keypoints = keypoints.reshape((-1,) + keypoints.shape[2:])
        _check_shapes(ee, keypoints)
        ee = np.array(ee, dtype=np.float64, order="C", copy=True)
        keypoints = np.array(keypoints, dtype=np.float64, order="C", copy=True)
        ee.flags.writeable = False
        keypoints.flags.writeable = False
        n = next(_INPUT_IDS)
        label = key if key is not None else f"inputs-{n}"
        handle = ResidentInputs(label, ee, keypoints, rollouts, timesteps, wire_id=f"{n}:{os.getpid()}")
        with self._lock:
            if self._residable(handle):
                try:
                    self._ensure_ready()
                    self._put(handle)
                except (_Died, _TimedOut):
                    self._respawn()  # the next call sends them inline
        return handle

    def release_inputs(self, inputs: ResidentInputs) -> None:
        """Let the worker forget `inputs` (sent with the next request; the handle stays usable)."""
        with self._lock:
            if inputs.wire_id in self._resident:
                self._resident.discard(inputs.wire_id)
                self._drops.append(inputs.wire_id)

    def _residable(self, inputs: ResidentInputs) -> bool:
        return inputs.nbytes <= self.config.max_resident_mb << 20

    def _take_drops(self) -> tuple[str, ...]:
        drops, self._drops = tuple(self._drops), []
        return drops

    def _put(self, inputs: ResidentInputs) -> None:
        self._send(
            ("put", inputs.wire_id, inputs.ee.shape, inputs.keypoints.shape, self._take_drops()),
            (inputs.ee, inputs.keypoints),
        )
        header, _ = self._recv(time.monotonic() + max(self.config.time_limit_s, self.config.start_timeout_s))
        if header.get("put") == inputs.wire_id and header.get("stored"):
            self._resident.add(inputs.wire_id)
        elif "put" not in header and "put_error" not in header:
            raise _Died("unexpected reply")

    # --- evaluation
    def evaluate(
        self, program: ConstraintProgram, ee: np.ndarray, keypoints: np.ndarray, grasped: np.ndarray
    ) -> EvalResult:
        """Evaluate every constraint of `program` on a batch of rows.

        Args:
            program: The program (its source is validated again here).
            ee: (B, 3) end-effector positions.
            keypoints: (B, K, 3) keypoint positions.
            grasped: (K,) bool, keypoints on the grasped object (for get_grasping_cost_by_keypoint_idx).
        """
        ee = np.ascontiguousarray(ee, dtype=np.float64)
        keypoints = np.ascontiguousarray(keypoints, dtype=np.float64)
        _check_shapes(ee, keypoints)
        return self._evaluate(program, ee, keypoints, grasped, None)

    def evaluate_inputs(self, program: ConstraintProgram, inputs: ResidentInputs, grasped: np.ndarray) -> EvalResult:
        """`evaluate` on inputs uploaded with `put_inputs`: only the program and a reference travel."""
        return self._evaluate(program, inputs.ee, inputs.keypoints, grasped, inputs)

    def rescore(
        self,
        program: ConstraintProgram,
        inputs: ResidentInputs,
        grasped: np.ndarray,
        *,
        mask: np.ndarray | None = None,
        mode: str = "scoped",
        rollouts: list[int] | None = None,
        timesteps: int | None = None,
    ) -> Rescore:
        """Eq. 2 of every rollout in `inputs` under `program`: one round trip, costs for all at once.

        The costs are those of `pipeline.selection.spatial.rollout_costs` (`spatial_cost` per rollout with the
        evaluation errors merged in), computed with `spatial_costs` over all rollouts together.

        Args:
            program: The (edited) program.
            inputs: From `put_inputs`, N*T rows in rollout-major order.
            grasped: (K,) bool.
            mask: (T, C) scope mask; default `scope_mask(program, T, mode)`.
            mode: "scoped" | "uniform", when `mask` is not given.
            rollouts: Rollout ids recorded in the costs (default 0..N-1).
            timesteps: T, when `inputs` was not given as (N, T, ...).
        """
        T = timesteps or inputs.timesteps
        if not T or inputs.rows % T:
            raise ValueError(f"rescore: cannot split {inputs.rows} rows into rollouts of T = {T} timesteps")
        n = inputs.rows // T
        res = self.evaluate_inputs(program, inputs, grasped)
        if mask is None:
            mask = _cost.scope_mask(program, T, mode)
        costs = _cost.spatial_costs(program, res.values.reshape(n, T, -1), mask, rollouts)
        if res.errors:
            costs = [dataclasses.replace(c, errors={**c.errors, **res.errors}) for c in costs]
        return Rescore(res, costs, mask)

    def _evaluate(self, program, ee, keypoints, grasped, inputs: ResidentInputs | None) -> EvalResult:
        grasped = np.asarray(grasped, dtype=bool)
        if grasped.shape != (keypoints.shape[1],):
            raise ValueError(f"Shape of grasped should be (K,) = ({keypoints.shape[1]},), got {grasped.shape}.")
        names = program.names
        B = ee.shape[0]
        values = np.full((B, len(names)), np.nan)
        col = {n: i for i, n in enumerate(names)}
        errors: dict[str, str] = {}
        vec: dict[str, bool] = {}
        with self._lock:
            comp = self._compiled_for(program)
            if comp.program_error:
                for n in names:
                    errors[n] = f"{n}: not evaluated: program error: {comp.program_error}"
                return EvalResult(values, errors, False, names, vec)
            pending = []
            for n in names:
                if n in comp.errors:
                    errors[n] = comp.errors[n]
                elif n not in comp.names:
                    errors[n] = f"{n}: not defined as a constraint in the program source"
                elif (comp.key, n) in self._hung:
                    errors[n] = self._hung[(comp.key, n)]
                else:
                    pending.append(n)
            if B == 0:
                return EvalResult(values, errors, True, names, vec)
            misses = 0
            while pending:
                load_error = self._hung.get((comp.key, "<module>"))
                if not load_error:
                    self._ensure_ready()
                    before = len(pending)
                    pending, load_error = self._run_batch(comp, pending, ee, keypoints, grasped, inputs, values, col, errors, vec)
                    misses = misses + 1 if len(pending) == before else 0
                    if misses > 3 and pending:
                        load_error = "the worker keeps losing the program or its inputs"
                if load_error:
                    for n in pending:
                        errors[n] = f"{n}: not evaluated: {load_error}"
                    break
        return EvalResult(values, errors, bool(vec) and all(vec.values()), names, vec)

    def _run_batch(self, comp, pending, ee, kps, grasped, inputs, values, col, errors, vec):
        """One round trip (the program is loaded in the same one when the worker lacks it).

        Returns (constraints still to evaluate, program-level error or None).
        """
        done: set[str] = set()
        load = comp.key not in self._loaded
        spec = (comp.scalar_source, comp.batched_source, comp.mutating) if load else None
        if inputs is not None and inputs.wire_id in self._resident:
            ref, arrays = ("ref", inputs.wire_id), ()
        elif inputs is not None and self._residable(inputs):
            ref, arrays = ("put", inputs.wire_id, ee.shape, kps.shape), (ee, kps)
        else:
            ref, arrays = ("inline", ee.shape, kps.shape), (ee, kps)
        try:
            self._send(("run", comp.key, spec, tuple(pending), ref, grasped, self._take_drops()), arrays)
            if load:
                try:
                    header, _ = self._recv(time.monotonic() + self.config.time_limit_s)
                except _TimedOut:
                    err = f"module-level code timed out after {self.config.time_limit_s:g} s"
                    self._hung[(comp.key, "<module>")] = err
                    self._respawn()
                    return pending, err
                if "load_error" in header:
                    self._hung[(comp.key, "<module>")] = str(header["load_error"])
                    return pending, str(header["load_error"])
                if header.get("loaded") != comp.key:
                    raise _Died("unexpected reply")
                self._loaded.add(comp.key)
            deadline = time.monotonic() + self.config.time_limit_s
            while True:
                header, payload = self._recv(deadline)
                if header.get("done"):
                    if ref[0] == "put":
                        self._resident.add(inputs.wire_id)
                    return [], None
                if "missing" in header:
                    self._loaded.discard(comp.key)
                    return [n for n in pending if n not in done], None
                if "missing_inputs" in header:
                    self._resident.discard(inputs.wire_id if inputs is not None else "")
                    return [n for n in pending if n not in done], None
                if "input_error" in header:
                    return [n for n in pending if n not in done], f"the worker could not take the inputs ({header['input_error']})"
                name = header.get("name")
                if name not in col or name in done:
                    raise _Died("unexpected reply")
                vals = np.frombuffer(payload, dtype="<f8")
                if vals.shape != (ee.shape[0],):
                    raise _Died("malformed values")
                values[:, col[name]] = vals
                if header.get("error"):
                    errors[name] = str(header["error"])
                vec[name] = bool(header.get("vectorized"))
                done.add(name)
        except _Died as exc:
            if load and comp.key not in self._loaded:
                self._respawn()
                return pending, f"the worker process died while loading the program ({exc})"
            return self._overrun(comp, pending, done, errors, exc), None
        except _TimedOut as exc:
            return self._overrun(comp, pending, done, errors, exc), None

    def _overrun(self, comp, pending, done, errors, exc) -> list[str]:
        """The worker overran or died mid-batch: blame the running constraint, respawn, go on."""
        rest = [n for n in pending if n not in done]
        if rest:
            culprit = rest[0]
            if isinstance(exc, _TimedOut):
                msg = f"{culprit}: timed out after {self.config.time_limit_s:g} s"
            else:
                msg = f"{culprit}: the worker process died ({exc}); memory or CPU limit?"
            errors[culprit] = msg
            self._hung[(comp.key, culprit)] = msg
            rest = rest[1:]
        self._respawn()
        return rest

    def evaluator(self, program: ConstraintProgram, grasped: np.ndarray) -> "BatchEvaluator":
        """A callable (ee (B,3), keypoints (B,K,3)) -> (B, C) values, nan where a constraint failed."""
        return BatchEvaluator(self, program, np.asarray(grasped, dtype=bool))


class BatchEvaluator:
    """`sandbox.evaluator(program, grasped)`; the last result (with its errors) is kept in `.last`."""

    def __init__(self, sandbox: Sandbox, program: ConstraintProgram, grasped: np.ndarray):
        self.sandbox = sandbox
        self.program = program
        self.grasped = grasped
        self.last: EvalResult | None = None

    @property
    def names(self) -> tuple[str, ...]:
        return self.program.names

    def __call__(self, ee: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        self.last = self.sandbox.evaluate(self.program, ee, keypoints, self.grasped)
        return self.last.values


EvaluatorFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
