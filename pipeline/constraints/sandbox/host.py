"""The sandbox: evaluates constraint programs in a worker process under resource limits.

`Sandbox` is the host side: it validates and compiles each program again (`compiled.py`), sends it to
the worker (`process.py`, which says why a process and how the wire works) together with the inputs
or a reference to them, and collects one column of values per constraint.

Time (see `SandboxConfig`): each constraint has a deadline that scales with the batch rows, inside a
total budget per evaluation. The worker's own timer stops a constraint at its deadline and goes on;
one that does not answer (stuck in C) is killed with the worker, blamed, and a fresh worker finishes
the rest. When the budget is spent, every constraint not yet run is cut off at once. A time-out is
remembered for that program version and batch size only (`TimeoutMemory`): the next edit or version
tries again.

Resident inputs: `put_inputs` uploads rollouts once (when they are lifted) and returns a handle;
`evaluate_inputs` / `rescore` then send only the program (loaded in the same round trip) and a
reference. The parent keeps the arrays, so a respawned worker (after a time-out or a crash) gets
them again transparently on the next call.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import threading
import time
from collections import OrderedDict

import numpy as np

from pipeline.constraints.cost import scope_mask, spatial_costs
from pipeline.constraints.sandbox.caps import cap_text
from pipeline.constraints.sandbox.evaluator import BatchEvaluator
from pipeline.constraints.sandbox.compiled import CompiledProgram, compile_program, source_key, unchecked_program
from pipeline.constraints.sandbox.process import WorkerDied, WorkerProcess, WorkerTimedOut, layer_report
from pipeline.constraints.sandbox.timeouts import EvalRun, TimeoutMemory
from pipeline.constraints.sandbox.records import EvalResult, Rescore, ResidentInputs, SandboxConfig
from pipeline.core.types import ConstraintProgram

_INPUT_IDS = itertools.count(1)


def _check_shapes(ee: np.ndarray, keypoints: np.ndarray) -> None:
    if ee.ndim != 2 or ee.shape[1] != 3:
        raise ValueError(f"Shape of ee should be (B, 3), got {ee.shape}.")
    if keypoints.ndim != 3 or keypoints.shape[2] != 3 or keypoints.shape[0] != ee.shape[0]:
        raise ValueError(f"Shape of keypoints should be (B, K, 3) with B = {ee.shape[0]}, got {keypoints.shape}.")


class Sandbox:
    """Evaluates constraint programs in a worker process; a context manager.

    Thread-safe (one batch at a time); usable from any thread. A constraint over its deadline gets a
    time-out error and the others go on; the evaluation as a whole ends within its budget.
    """

    def __init__(self, config: SandboxConfig | None = None):
        self.config = config or SandboxConfig()
        self._lock = threading.RLock()
        self._compiled: OrderedDict[str, CompiledProgram] = OrderedDict()
        self._hung = TimeoutMemory()  # time-outs and module-level failures, per program version and batch size
        self._closed = False
        self.respawns = 0
        self._worker = WorkerProcess(self.config)

    # --- lifecycle
    def __enter__(self) -> "Sandbox":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the worker."""
        with self._lock:
            self._closed = True
            self._worker.kill()

    def __del__(self):  # best effort; close() is the API
        try:
            self._worker.kill()
        except Exception:  # noqa: BLE001
            pass

    def _respawn(self) -> None:
        self._worker.kill()
        self.respawns += 1
        self._worker = WorkerProcess(self.config)

    def _ensure_ready(self) -> None:
        if self._closed:
            raise RuntimeError("Sandbox is closed")
        if not self._worker.alive:
            self._respawn()
        self._worker.wait_ready()

    @property
    def layers(self) -> dict[str, dict]:
        """Which sandbox layers are active, each {"active": bool, "detail": why / what} (starts the worker)."""
        with self._lock:
            self._ensure_ready()
            return layer_report(self.config, self._worker.layers)

    # --- programs
    def _compiled_for(self, program: ConstraintProgram) -> CompiledProgram:
        key = source_key(program.source)
        comp = self._compiled.get(key)
        if comp is None:
            limits = self.config.program_limits
            if self.config.test_only_skip_ast_check:
                comp = unchecked_program(program.source, limits)
            else:
                comp = compile_program(program.source, limits)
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
                except (WorkerDied, WorkerTimedOut):
                    self._respawn()  # the next call sends them inline
        return handle

    def release_inputs(self, inputs: ResidentInputs) -> None:
        """Let the worker forget `inputs` (sent with the next request; the handle stays usable)."""
        with self._lock:
            if inputs.wire_id in self._worker.resident:
                self._worker.resident.discard(inputs.wire_id)
                self._worker.drops.append(inputs.wire_id)

    def _residable(self, inputs: ResidentInputs) -> bool:
        return inputs.nbytes <= self.config.max_resident_mb << 20

    def _put(self, inputs: ResidentInputs) -> None:
        worker = self._worker
        worker.send(
            ("put", inputs.wire_id, inputs.ee.shape, inputs.keypoints.shape, worker.take_drops()),
            (inputs.ee, inputs.keypoints),
        )
        header, _ = worker.recv(time.monotonic() + max(self.config.time_limit_s, self.config.start_timeout_s))
        if header.get("put") == inputs.wire_id and header.get("stored"):
            worker.resident.add(inputs.wire_id)
        elif "put" not in header and "put_error" not in header:
            raise WorkerDied("unexpected reply")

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
            mask = scope_mask(program, T, mode)
        costs = spatial_costs(program, res.values.reshape(n, T, -1), mask, rollouts)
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
        errors: dict[str, str] = {}
        vec: dict[str, bool] = {}
        with self._lock:
            comp = self._compiled_for(program)
            if comp.program_error:
                why = cap_text(comp.program_error, 1000)
                for n in names:
                    errors[n] = cap_text(f"{n}: not evaluated: program error: {why}")
                return EvalResult(values, errors, False, names, vec)
            pending = []
            version = (comp.key, program.version, B)
            for n in names:
                if n in comp.errors:
                    errors[n] = cap_text(comp.errors[n])
                elif n not in comp.names:
                    errors[n] = cap_text(f"{n}: not defined as a constraint in the program source")
                elif self._hung.get(version, n):
                    errors[n] = self._hung.get(version, n)
                else:
                    pending.append(n)
            if B == 0:
                return EvalResult(values, errors, True, names, vec)
            run = EvalRun(comp, version, ee, keypoints, grasped, inputs, values, {n: i for i, n in enumerate(names)},
                       errors, vec, self.config.per_constraint_s(B), self.config.budget_s(B))
            misses = 0
            while pending:
                load_error = self._hung.get(version, "<module>")
                if not load_error and time.monotonic() >= run.t_end:
                    for n in pending:
                        errors[n] = cap_text(f"{n}: not evaluated: the evaluation's time budget of {run.budget_s:.3g} s "
                                             f"ran out ({len(pending)} constraints cut off together)")
                    break
                if not load_error:
                    self._ensure_ready()
                    before = len(pending)
                    pending, load_error = self._run_batch(run, pending)
                    misses = misses + 1 if len(pending) == before else 0
                    if misses > 3 and pending:
                        load_error = "the worker keeps losing the program or its inputs"
                if load_error:
                    for n in pending:
                        errors[n] = cap_text(f"{n}: not evaluated: {load_error}")
                    break
        return EvalResult(values, errors, bool(vec) and all(vec.values()), names, vec)

    def _run_batch(self, run: EvalRun, pending: list[str]) -> tuple[list[str], str | None]:
        """One round trip (the program is loaded in the same one when the worker lacks it).

        Returns (constraints still to evaluate, program-level error or None).
        """
        worker, comp, inputs, cfg = self._worker, run.comp, run.inputs, self.config
        ee, kps = run.ee, run.kps
        done: list[str] = []
        load = comp.key not in worker.loaded
        spec = (comp.scalar_source, comp.batched_source, comp.mutating) if load else None
        if inputs is not None and inputs.wire_id in worker.resident:
            ref, arrays = ("ref", inputs.wire_id), ()
        elif inputs is not None and self._residable(inputs):
            ref, arrays = ("put", inputs.wire_id, ee.shape, kps.shape), (ee, kps)
        else:
            ref, arrays = ("inline", ee.shape, kps.shape), (ee, kps)
        try:
            left = max(run.t_end - time.monotonic(), 1e-3)
            timing = (run.per_s, left)
            worker.send(("run", comp.key, spec, tuple(pending), ref, run.grasped, worker.take_drops(), timing), arrays)
            if load:
                try:
                    header, _ = worker.recv(time.monotonic() + cfg.time_limit_s)
                except WorkerTimedOut:
                    err = f"module-level code timed out after {cfg.time_limit_s:g} s"
                    self._hung.put(run.version, "<module>", err)
                    self._respawn()
                    return pending, err
                if "load_error" in header:
                    err = cap_text(header["load_error"])
                    self._hung.put(run.version, "<module>", err)
                    return pending, err
                if header.get("loaded") != comp.key:
                    raise WorkerDied("unexpected reply")
                worker.loaded.add(comp.key)
            t_last = time.monotonic()
            hard_end = t_last + left + cfg.kill_grace_s
            while True:
                deadline = min(t_last + run.per_s + cfg.kill_grace_s, hard_end)
                header, payload = worker.recv(deadline, max_payload=8 * ee.shape[0])
                t_last = time.monotonic()
                if header.get("done"):
                    if ref[0] == "put":
                        worker.resident.add(inputs.wire_id)
                    return [], None
                if "budget_out" in header:  # the rest are cut off together by the caller
                    run.t_end = min(run.t_end, t_last)
                    return [n for n in pending if n not in done], None
                if "missing" in header:
                    worker.loaded.discard(comp.key)
                    return [n for n in pending if n not in done], None
                if "missing_inputs" in header:
                    worker.resident.discard(inputs.wire_id if inputs is not None else "")
                    return [n for n in pending if n not in done], None
                if "input_error" in header:
                    why = cap_text(header["input_error"], 500)
                    return [n for n in pending if n not in done], f"the worker could not take the inputs ({why})"
                if header.get("j") != len(done):
                    raise WorkerDied("unexpected reply")
                name = pending[len(done)]
                vals = np.frombuffer(payload, dtype="<f8")
                if vals.shape != (ee.shape[0],):
                    raise WorkerDied("malformed values")
                run.values[:, run.col[name]] = vals
                if header.get("error"):
                    run.errors[name] = cap_text(header["error"])
                    if header.get("timed_out"):
                        self._hung.put(run.version, name, run.errors[name])
                run.vec[name] = bool(header.get("vectorized"))
                done.append(name)
        except WorkerDied as exc:
            if load and comp.key not in worker.loaded:
                self._respawn()
                return pending, f"the worker process died while loading the program ({cap_text(exc, 500)})"
            return self._overrun(run, pending, done, exc), None
        except WorkerTimedOut as exc:
            return self._overrun(run, pending, done, exc), None

    def _overrun(self, run: EvalRun, pending, done, exc) -> list[str]:
        """The worker did not answer in time or died mid-batch: blame the running constraint, respawn, go on."""
        rest = [n for n in pending if n not in done]
        if rest:
            culprit = rest[0]
            if isinstance(exc, WorkerTimedOut):
                msg = f"{culprit}: timed out after {run.per_s:.3g} s (stuck; the worker was killed)"
            else:
                msg = f"{culprit}: the worker process died ({exc}); memory or CPU limit?"
            run.errors[culprit] = cap_text(msg)
            self._hung.put(run.version, culprit, run.errors[culprit])
            rest = rest[1:]
        self._respawn()
        return rest

    def evaluator(self, program: ConstraintProgram, grasped: np.ndarray) -> BatchEvaluator:
        """A callable (ee (B,3), keypoints (B,K,3)) -> (B, C) values, nan where a constraint failed."""
        return BatchEvaluator(self, program, np.asarray(grasped, dtype=bool))
