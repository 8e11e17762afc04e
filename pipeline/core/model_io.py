"""Plumbing shared by the real-model backends: device and dtype from a config, a clear error when
weights are not on this machine, and running an external model command (with a time-out, progress
lines and cancellation).

Nothing here imports torch at module level, so the core install (and the embedded backends) never
pays for it.
"""

from __future__ import annotations

import importlib
import os
import queue
import re
import shlex
import signal
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Any

from pipeline.core.context import StageContext

MODELS_EXTRA = "pip install 'emboalign-viz[models]'"


class WeightsMissing(FileNotFoundError):
    """A model's weights (or its config) are not on this machine; the message says how to get them."""


class ExternalCommandError(RuntimeError):
    """An external model command failed, timed out or wrote nothing usable; the message has its stderr."""


def require(module: str, what: str) -> Any:
    """Import an optional heavy dependency, or raise ImportError naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"{what} needs the Python package {module!r} ({e}); install it with {MODELS_EXTRA}.") from e


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when a GPU is visible, else 'cpu'; anything else is returned as given."""
    if device != "auto":
        return device
    torch = require("torch", "device selection")
    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_dtype(dtype: str) -> Any:
    """'float32' | 'float16' | 'bfloat16' -> the torch dtype."""
    torch = require("torch", "dtype selection")
    table = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}
    if dtype not in table:
        raise ValueError(f"dtype should be one of {', '.join(table)}, got {dtype!r}.")
    return table[dtype]


def weights_missing_message(what: str, model_id: str, local_files_only: bool, download_hint: str, cause: Exception) -> str:
    """The one wording used by every backend when `from_pretrained` finds nothing."""
    where = (
        "a local folder or the Hugging Face cache (local_files_only=True, so no download was tried)"
        if local_files_only
        else "a local folder, the Hugging Face cache or the hub"
    )
    return (
        f"{what}: no weights for {model_id!r} in {where}. Get them on a machine with hub access, e.g. "
        f"`{download_hint}`, copy the folder here and pass its path as the checkpoint "
        f"(or set local_files_only=False where the hub is reachable). Cause: {type(cause).__name__}: "
        f"{str(cause).splitlines()[0] if str(cause) else ''}"
    )


# ----------------------------------------------------------------------------------------------
# External commands
# ----------------------------------------------------------------------------------------------

_PROGRESS = re.compile(r"^\s*PROGRESS\s+([0-9]*\.?[0-9]+)\s*(.*)$")
_PERCENT = re.compile(r"(\d{1,3}(?:\.\d+)?)\s*%")


@dataclass(frozen=True)
class CommandResult:
    """What an external command left behind (tails only: a model's log can be long)."""

    argv: tuple[str, ...]
    returncode: int
    stdout_tail: str
    stderr_tail: str
    duration_s: float


def format_command(template: str, values: dict[str, str]) -> list[str]:
    """Split a command template like a shell would, then fill `{name}` fields in each word.

    Splitting before filling keeps a path with spaces one argument. No shell runs the command.
    """
    words = shlex.split(template)
    if not words:
        raise ValueError("the external command template is empty.")
    try:
        return [w.format(**values) for w in words]
    except KeyError as e:
        raise ValueError(
            f"command template {template!r} uses {{{e.args[0]}}}, which is not provided; "
            f"available: {', '.join('{' + k + '}' for k in values)}."
        ) from None
    except (IndexError, ValueError) as e:
        raise ValueError(f"command template {template!r} is not a valid format string: {e}") from None


def natural_path_key(path: Any) -> list[Any]:
    """Sort key for the files an external command wrote: digit runs of the whole path compare as numbers."""
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", str(path))]


def run_command(
    argv: list[str],
    *,
    timeout_s: float,
    ctx: StageContext | None = None,
    cwd: str | None = None,
    label: str = "external command",
    tail_chars: int = 4000,
) -> CommandResult:
    """Run `argv` to completion, forwarding progress lines, and raise on failure.

    stdout lines `PROGRESS <fraction> <text>` (fraction in [0, 1]) or lines holding `NN%` move the
    stage's progress; every other line is shown as progress text. The process (and its children, it
    runs in its own session) is killed on time-out or when the user cancels.

    Raises:
        ExternalCommandError: the command could not start, exited non-zero or timed out; the
            message carries the tail of its stderr.
        pipeline.core.context.Cancelled: the user cancelled.
    """
    ctx = ctx or StageContext()
    t0 = time.monotonic()
    with tempfile.TemporaryFile(mode="w+t") as err:
        try:
            proc = subprocess.Popen(
                argv, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL, text=True, cwd=cwd,
                start_new_session=True, bufsize=1,
            )
        except OSError as e:
            raise ExternalCommandError(f"{label}: could not start {argv[0]!r}: {e}") from e
        lines: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                lines.put(line.rstrip("\n"))
            lines.put(None)

        reader = threading.Thread(target=pump, daemon=True)
        reader.start()
        out_tail: list[str] = []
        fraction = 0.0
        eof = False
        try:
            while not (eof and proc.poll() is not None):
                if ctx.cancelled():
                    _kill(proc)
                    ctx.check()
                if time.monotonic() - t0 > timeout_s:
                    _kill(proc)
                    err.seek(0)
                    raise ExternalCommandError(
                        f"{label}: timed out after {timeout_s:g} s and was killed: {shlex.join(argv)}\n"
                        f"stderr (tail):\n{_tail(err.read(), tail_chars)}"
                    )
                try:
                    line = lines.get(timeout=0.05)
                except queue.Empty:
                    continue
                if line is None:
                    eof = True
                    continue
                out_tail.append(line)
                del out_tail[:-200]
                m = _PROGRESS.match(line)
                if m:
                    fraction = min(max(float(m.group(1)), 0.0), 1.0)
                    ctx.progress(fraction, m.group(2) or label)
                    continue
                p = _PERCENT.search(line)
                if p and float(p.group(1)) <= 100:
                    fraction = float(p.group(1)) / 100.0
                ctx.progress(fraction, line[:160])
        finally:
            if proc.poll() is None:
                _kill(proc)
        reader.join(timeout=1.0)
        err.seek(0)
        stderr = err.read()
    result = CommandResult(
        argv=tuple(argv), returncode=int(proc.returncode), stdout_tail=_tail("\n".join(out_tail), tail_chars),
        stderr_tail=_tail(stderr, tail_chars), duration_s=time.monotonic() - t0,
    )
    if result.returncode != 0:
        raise ExternalCommandError(
            f"{label}: exited with status {result.returncode}: {shlex.join(argv)}\nstderr (tail):\n{result.stderr_tail}"
        )
    return result


def _tail(text: str, n: int) -> str:
    return text if len(text) <= n else "..." + text[-n:]


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        proc.kill()
    proc.wait()
