"""Atomic file writes and JSON reads for the session store.

Every write goes to a temp file in the same directory, is fsynced and then ``os.replace``-d over the
target, so a crash never leaves a truncated file behind; the directory is fsynced after the rename.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any, Callable

from emboalign_viz.store.schema import SessionError


def atomic_write(path: Path, write: Callable[[Any], None]) -> None:
    """Write a file atomically: ``write(fileobj)`` fills a temp file that then replaces ``path``.

    If ``write`` raises, the temp file is removed and any existing ``path`` is left untouched.
    """
    path = Path(path)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path: Path, obj: Any) -> None:
    """Strict JSON (no NaN), indented; the text is built before the file is touched."""
    data = (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode("utf-8")
    atomic_write_bytes(path, data)


def fsync_dir(path: Path) -> None:
    """Flush a directory entry (a rename into it) to disk; best effort where directories cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_json(path: Path, label: str) -> Any:
    """Load a JSON file; a missing or malformed file is a SessionError naming ``label``."""
    try:
        return json.loads(Path(path).read_text("utf-8"))
    except FileNotFoundError:
        raise SessionError(label, "(file)", "file is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SessionError(label, "(file)", f"not valid JSON: {e}") from None
