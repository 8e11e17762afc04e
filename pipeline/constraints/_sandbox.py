"""The sandbox: evaluates constraint programs in a worker process under resource limits.

Why a process: signal timers only work on the main thread and a memory rlimit would cap the whole
server (DESIGN.md section 4). The worker is a fresh interpreter (`python -I`, minimal environment),
not a fork of a threaded server, and not a multiprocessing child either: those re-import the app's
`__main__` on every respawn and exchange pickles in both directions; here only the trusted parent
sends pickles and the worker answers with JSON plus raw float64 bytes.
"""

from __future__ import annotations

import ast
import hashlib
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

from pipeline.types import ConstraintProgram

from . import _parse, _transform

_HERE = Path(__file__).resolve().parent
_BOOT = (
    "import sys, json; cfg = json.loads(sys.argv[1]); sys.path[:0] = cfg['path']; "
    "import _worker; _worker.main(cfg)"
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
    worker_stderr: bool = False  # pass the worker's stderr through (debugging)


@dataclass(frozen=True)
class EvalResult:
    """Constraint values of one batch."""

    values: np.ndarray  # (B, C) float64; nan where the constraint failed for that row
    errors: dict[str, str]  # constraint name -> message (compile, run-time, time-out)
    vectorized: bool  # every evaluated constraint ran in its batched form
    names: tuple[str, ...] = ()  # (C,) column names, the program's constraints in order
    per_constraint_vectorized: dict[str, bool] | None = None


def _grow_pipe(fd: int, size: int = 1 << 20) -> None:
    """Fewer round trips for a batch of a few hundred kB (Linux F_SETPIPE_SZ; a no-op elsewhere)."""
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), size)
    except (ImportError, OSError):
        pass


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
    scalar_source: str  # the program text itself (line numbers in messages are the user's)
    batched_source: str  # the rewritten functions (see _transform.py)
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
        batched = _transform.batched_source(funcs)
    except Exception:  # noqa: BLE001 - no batched form: the worker loops
        batched = ""
    return _Compiled(key, names, errors, None, source, batched, mutating)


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
    def _send(self, msg) -> None:
        data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            fd = self._proc.stdin.fileno()
            os.write(fd, struct.pack(">I", len(data)))
            view = memoryview(data)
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

    def _load(self, comp: _Compiled) -> str | None:
        """Make sure the worker holds `comp`; returns a program-level error or None."""
        if comp.key in self._loaded:
            return None
        hung = self._hung.get((comp.key, "<module>"))
        if hung:
            return hung
        self._send(("load", comp.key, comp.scalar_source, comp.batched_source, comp.mutating))
        try:
            header, _ = self._recv(time.monotonic() + self.config.time_limit_s)
        except _TimedOut:
            err = f"module-level code timed out after {self.config.time_limit_s:g} s"
            self._hung[(comp.key, "<module>")] = err
            self._respawn()
            return err
        if "load_error" in header:
            self._hung[(comp.key, "<module>")] = str(header["load_error"])
            return str(header["load_error"])
        self._loaded.add(comp.key)
        return None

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
        grasped = np.asarray(grasped, dtype=bool)
        if ee.ndim != 2 or ee.shape[1] != 3:
            raise ValueError(f"Shape of ee should be (B, 3), got {ee.shape}.")
        if keypoints.ndim != 3 or keypoints.shape[2] != 3 or keypoints.shape[0] != ee.shape[0]:
            raise ValueError(f"Shape of keypoints should be (B, K, 3) with B = {ee.shape[0]}, got {keypoints.shape}.")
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
            while pending:
                self._ensure_ready()
                try:
                    load_error = self._load(comp)
                except _Died as exc:
                    load_error = f"the worker process died while loading the program ({exc})"
                    self._respawn()
                if load_error:
                    for n in pending:
                        errors[n] = f"{n}: not evaluated: {load_error}"
                    break
                pending = self._run_batch(comp, pending, ee, keypoints, grasped, values, col, errors, vec)
        return EvalResult(values, errors, bool(vec) and all(vec.values()), names, vec)

    def _run_batch(self, comp, pending, ee, kps, grasped, values, col, errors, vec) -> list[str]:
        """One round trip; returns the constraints still to evaluate (after an overrun or a crash)."""
        done: set[str] = set()
        try:
            self._send(("eval", comp.key, tuple(pending), ee, kps, grasped))
            deadline = time.monotonic() + self.config.time_limit_s
            while True:
                header, payload = self._recv(deadline)
                if header.get("done"):
                    return []
                if "missing" in header:
                    self._loaded.discard(comp.key)
                    return [n for n in pending if n not in done]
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
        except (_TimedOut, _Died) as exc:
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
