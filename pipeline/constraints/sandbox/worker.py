"""The sandbox worker: a separate interpreter that runs constraint programs under resource limits.

Started by `host.Sandbox` (through `process.WorkerProcess`) as `python -I -c <boot>` with this folder
on sys.path; it imports only the standard library, numpy and the flat modules of this folder
(`programs`, which loads `runtime` and the rest, and `whitelist`). This module is the process: its
resource limits, the request loop and the wire. Requests (from the trusted parent) are a
length-prefixed pickle followed by raw float64 bytes (the input arrays, never pickled); replies are
length-prefixed JSON headers followed by raw float64 bytes, so the parent never unpickles anything
this process produced.

Inputs may stay resident between requests (`put`, or `run` with a `put` reference), so that after an
edit only the new program and a reference travel. Resident arrays are views of immutable `bytes`:
numpy cannot make them writeable, so no program can change what a later evaluation reads.

Start-up order: warm up numpy's lazy imports, put the OS layers in place (`layers.py`: privilege drop,
namespaces, seccomp), then the resource limits; `ready` carries which layers are active and why not.
Time: each constraint runs under an interval timer (`per_constraint_s`, the parent's scaled deadline)
and the whole request under `budget_s`; when the budget runs out every constraint not yet run is cut
off at once (`budget_out`), so hanging constraints cost the budget, not their number times the limit.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import resource
import signal
import struct
import sys
from collections import OrderedDict

import numpy as np
import caps  # flat imports: this folder is on sys.path
import layers as L
import programs as P

_IN = 0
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


def _send(header: dict, payload: bytes = b"") -> None:
    """One reply; every string in the header is capped (`caps.MESSAGE_CHARS`), whatever made it."""
    header = {k: caps.cap_text(v) if isinstance(v, str) else v for k, v in header.items()}
    h = json.dumps(header).encode()
    data = struct.pack(">II", len(h), len(payload)) + h + payload
    view = memoryview(data)
    while view:
        k = os.write(_OUT, view)
        view = view[k:]


def _open_fds() -> list[int]:
    """The fds open now (read before the privilege drop, which makes /proc/self/fd unreadable)."""
    if os.path.isdir("/proc/self/fd"):
        return [int(x) for x in os.listdir("/proc/self/fd")]
    return [0, 1, 2, _OUT]


def _set_limits(cfg: dict, fds: list[int]) -> None:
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
    used = resource.getrusage(resource.RUSAGE_SELF)
    spent = used.ru_utime + used.ru_stime
    soft = int(math.ceil(spent + seconds * 4 + 2))
    try:
        _, hard = resource.getrlimit(resource.RLIMIT_CPU)
        resource.setrlimit(resource.RLIMIT_CPU, (soft, hard))
    except (ValueError, OSError):
        pass


def main(cfg: dict) -> None:
    """Serve requests on stdin until it closes (or an `exit` request); `cfg` is the boot config."""
    global _OUT
    _OUT = os.dup(1)
    os.dup2(2, 1)  # anything printed by accident goes to stderr, never into the reply pipe
    _warm_up()
    fds = _open_fds()
    wanted = cfg.get("test_only_os_layers")
    active = L.install(L.LAYERS if wanted is None else tuple(wanted))
    cfg["seccomp_active"] = active["seccomp"]["active"]
    _set_limits(cfg, fds)
    signal.signal(signal.SIGALRM, P.on_alarm)
    programs: dict[str, P.Program] = {}
    resident = _Resident(int(cfg.get("max_resident_mb", 64)) << 20)
    grasped_ref: list = [np.zeros(0, bool)]
    _send({"ready": True, "pid": os.getpid(), "layers": active})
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
        if op == "run":  # ("run", key, load spec | None, names, inputs, grasped, drops, (per s, budget s)) + raw
            _, key, spec, names, inputs, grasped, drops, (per_s, budget_s) = msg
            for d in drops:
                resident.drop(d)
            if spec is not None:
                _cpu_backstop(cfg["time_limit_s"])
                reply = P.load(programs, key, spec, grasped_ref, cfg)
                _send(reply)
                if "loaded" not in reply:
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
            _cpu_backstop(budget_s)
            timing = (float(per_s), float(budget_s))
            for header, payload in P.evaluate(prog, names, ee, kps, grasped, grasped_ref, cfg, inputs_key, timing):
                _send(header, payload)
            del ee, kps
            continue
        _send({"unknown": str(op)})


if __name__ == "__main__":  # pragma: no cover - started through the boot line
    main(json.loads(sys.argv[1]))

