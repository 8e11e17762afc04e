"""The sandbox worker process and the pipes to it: start, kill, and the framing of both directions.

Why a process: signal timers only work on the main thread and a memory rlimit would cap the whole
server. The worker is a fresh interpreter (`python -I`, minimal environment, its own session), not
a fork of a threaded server, and not a multiprocessing child either: those re-import the app's
`__main__` on every respawn and exchange pickles in both directions; here only the trusted parent
sends pickles (the input arrays follow them as raw bytes) and the worker answers with JSON headers
plus raw float64 bytes. Host side.

Replies are capped: a header over `max_reply_header_kb` or a payload over what the request can
produce (8 bytes per row) is a malformed reply, and the worker is killed; the parent never buffers
more than that. The worker's `ready` says which OS layers it put in place (`layers.py`).
"""

from __future__ import annotations

import json
import os
import pickle
import select
import struct
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pipeline.constraints.sandbox.records import SandboxConfig

try:
    import fcntl
except ImportError:  # not on this platform: pipes keep their default size
    fcntl = None

_HERE = Path(__file__).resolve().parent
_BOOT = (
    "import sys, json; cfg = json.loads(sys.argv[1]); sys.path[:0] = cfg['path']; "
    "import worker; worker.main(cfg)"
)


class WorkerDied(Exception):
    """The worker exited, closed its pipe or answered something malformed."""


class WorkerTimedOut(Exception):
    """No complete reply came before the deadline."""


def _grow_pipe(fd: int, size: int = 1 << 20) -> None:
    """Fewer round trips for a batch of a few hundred kB (Linux F_SETPIPE_SZ; a no-op elsewhere)."""
    if fcntl is None:
        return
    try:
        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), size)
    except OSError:
        pass


class WorkerProcess:
    """One started worker process, and what it holds: a fresh worker starts with nothing.

    Not thread-safe; `Sandbox` serializes every use under its lock.
    """

    def __init__(self, config: SandboxConfig):
        self.config = config
        cfg = asdict(config) | {"path": [str(_HERE), str(Path(np.__file__).resolve().parents[1])]}
        env = {
            "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
            "OPENBLAS_NUM_THREADS": "1",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "PYTHONDONTWRITEBYTECODE": "1",
        }
        self.proc: subprocess.Popen | None = subprocess.Popen(
            [sys.executable, "-I", "-c", _BOOT, json.dumps(cfg)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=None if config.worker_stderr else subprocess.DEVNULL,
            env=env,
            cwd=str(_HERE),
            start_new_session=True,
        )
        for f in (self.proc.stdin, self.proc.stdout):
            _grow_pipe(f.fileno())
        self._buf = bytearray()
        self._ready = False
        self.loaded: set[str] = set()  # keys of the programs this worker has loaded
        self.resident: set[str] = set()  # wire ids of the inputs it holds
        self.drops: list[str] = []  # wire ids for it to forget, sent with the next request
        self.layers: dict[str, dict] = {}  # what the worker's `ready` said about its OS layers

    @property
    def alive(self) -> bool:
        """Whether the process is still running (it may not have answered `ready` yet)."""
        return self.proc is not None and self.proc.poll() is None

    def wait_ready(self) -> None:
        """Wait (up to `start_timeout_s`) for the worker's `ready`, once."""
        if not self._ready:
            header, _ = self.recv(time.monotonic() + self.config.start_timeout_s)
            if not header.get("ready"):
                raise RuntimeError(f"sandbox worker did not start: {str(header)[:500]}")
            layers = header.get("layers")
            self.layers = layers if isinstance(layers, dict) else {}
            self._ready = True

    def kill(self) -> None:
        """Kill the process and close its pipes (idempotent)."""
        proc, self.proc = self.proc, None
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

    def take_drops(self) -> tuple[str, ...]:
        """The wire ids to forget, handed over once (to go with the request being built)."""
        drops, self.drops = tuple(self.drops), []
        return drops

    def send(self, msg, arrays: tuple[np.ndarray, ...] = ()) -> None:
        """A pickled message, then the raw bytes of `arrays` (C-contiguous float64), in one request."""
        data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        raw = sum(a.nbytes for a in arrays)
        try:
            fd = self.proc.stdin.fileno()
            for buf in (struct.pack(">II", len(data), raw) + data, *(memoryview(a).cast("B") for a in arrays)):
                view = memoryview(buf)
                while view:
                    view = view[os.write(fd, view) :]
        except (BrokenPipeError, OSError, ValueError) as exc:
            raise WorkerDied(str(exc)) from exc

    def recv(self, deadline: float, max_payload: int = 0) -> tuple[dict, bytes]:
        """The next reply: (JSON header, raw payload bytes); `WorkerTimedOut` past `deadline`.

        `WorkerDied` for a reply over the caps (header `max_reply_header_kb`, payload `max_payload` bytes).
        """
        fd = self.proc.stdout.fileno()
        max_header = self.config.max_reply_header_kb << 10
        while True:
            if len(self._buf) >= 8:
                hn, pn = struct.unpack(">II", self._buf[:8])
                if hn > max_header or pn > max_payload:
                    raise WorkerDied(f"a reply over the cap ({hn} header + {pn} payload bytes; "
                                     f"at most {max_header} + {max_payload})")
                if len(self._buf) >= 8 + hn + pn:
                    header = json.loads(bytes(self._buf[8 : 8 + hn]))
                    payload = bytes(self._buf[8 + hn : 8 + hn + pn])
                    del self._buf[: 8 + hn + pn]
                    if not isinstance(header, dict):
                        raise WorkerDied("malformed reply")
                    return header, payload
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise WorkerTimedOut
            ready, _, _ = select.select([fd], [], [], remaining)
            if not ready:
                raise WorkerTimedOut
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                code = self.proc.wait(timeout=5)
                raise WorkerDied(f"exit code {code}" if code >= 0 else f"killed by signal {-code}")
            self._buf += chunk


def layer_report(config: SandboxConfig, worker_layers: dict) -> dict[str, dict]:
    """Every sandbox layer, {"active": bool, "detail": str}: the AST whitelist (host) and the worker's."""
    report = {"ast": {"active": not config.test_only_skip_ast_check,
                      "detail": "whitelist of node types, names and attributes; restricted builtins and numpy"
                      if not config.test_only_skip_ast_check else "switched off (test-only setting)"}}
    for name in ("drop", "net_ns", "user_ns", "seccomp"):
        got = worker_layers.get(name)
        if isinstance(got, dict):
            report[name] = {"active": bool(got.get("active")), "detail": str(got.get("detail", ""))[:500]}
        else:
            report[name] = {"active": False, "detail": "the worker did not report it"}
    report["rlimits"] = {"active": True, "detail": f"address space +{config.memory_mb} MB, no new files or "
                         "processes, no file growth, CPU backstop"}
    return report
