"""The files of one stored value: a stage output version or a small value file.

A stage output version is a folder ``<stage>/vN/`` holding ``output.json`` (the `codec` tree),
``arrays.npz`` and the side files (video, images, program source). It is written into a temp folder
that is renamed into place, so a half-written version never appears under its name. A small value
(a verdict, evaluation-only data) is ``<stem>.json`` plus ``<stem>.npz`` beside it, without side files.
The formats are written down in ``docs/session-format.md``.
"""

from __future__ import annotations

import io
import os
import secrets
import shutil
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from emboalign_viz.store import codec
from emboalign_viz.store.atomic import atomic_write_bytes, atomic_write_json, fsync_dir, read_json
from emboalign_viz.store.schema import OUTPUT_SCHEMA_NAME, SCHEMA_VERSION, SessionError


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The compressed .npz file of ``arrays`` (no pickles), built in memory."""
    buf = io.BytesIO()
    np.savez_compressed(buf, allow_pickle=False, **arrays)
    return buf.getvalue()


def write_version(folder: Path, stage: str, version: int, obj: Any) -> list[str]:
    """Write ``obj`` as ``folder/v<version>/`` (``folder`` is the stage's folder); returns the file names in it.

    The value is encoded before any file is touched; on any failure the temp folder is removed and
    nothing named ``v<version>`` appears.
    """
    tree, arrays, side = codec.encode(obj)
    folder.mkdir(exist_ok=True)
    doc = {
        "schema": OUTPUT_SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "stage": stage,
        "version": version, "type": type(obj).__name__, "arrays": "arrays.npz" if arrays else None,
        "files": sorted(side), "value": tree,
    }
    tmp = folder / f".v{version}.tmp-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        names = ["output.json"]
        atomic_write_json(tmp / "output.json", doc)
        if arrays:
            atomic_write_bytes(tmp / "arrays.npz", npz_bytes(arrays))
            names.append("arrays.npz")
        for name, data in side.items():
            atomic_write_bytes(tmp / name, data)
            names.append(name)
        os.rename(tmp, folder / f"v{version}")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(folder)
    return names


def load_version(folder: Path, expected_type: str | None = None) -> Any:
    """Read a stage output version folder back; ``expected_type`` is the type the manifest names."""
    label = str(folder / "output.json")
    doc = read_json(folder / "output.json", label)
    if not isinstance(doc, dict) or "value" not in doc:
        raise SessionError(label, "value", "expected an object with a 'value' field")
    if not isinstance(doc.get("schema_version"), int) or doc["schema_version"] > SCHEMA_VERSION:
        raise SessionError(label, "schema_version",
                           f"expected an integer <= {SCHEMA_VERSION}, got {doc.get('schema_version')!r}")
    if expected_type is not None and doc.get("type") != expected_type:
        raise SessionError(label, "type", f"expected {expected_type} (as the manifest says), got {doc.get('type')!r}")
    npz = doc.get("arrays")
    if npz not in (None, "arrays.npz"):
        raise SessionError(label, "arrays", f"expected 'arrays.npz' or null, got {npz!r}")
    return decode_value(doc["value"], folder, label, npz)


def write_value(folder: Path, stem: str, value: Any) -> None:
    """Write ``folder/<stem>.json`` (+ ``<stem>.npz``) for a value without side files."""
    tree, arrays, _ = codec.encode(value, side_files=False)
    folder.mkdir(exist_ok=True)
    doc = {"schema": OUTPUT_SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "type": type(value).__name__,
           "arrays": f"{stem}.npz" if arrays else None, "files": [], "value": tree}
    if arrays:
        atomic_write_bytes(folder / f"{stem}.npz", npz_bytes(arrays))
    atomic_write_json(folder / f"{stem}.json", doc)


def load_value(path: Path) -> Any:
    """Read a value written by `write_value` (its .npz must sit in the same folder)."""
    doc = read_json(path, str(path))
    if not isinstance(doc, dict) or "value" not in doc:
        raise SessionError(str(path), "value", "expected an object with a 'value' field")
    npz = doc.get("arrays")
    if npz is not None and (not isinstance(npz, str) or "/" in npz):
        raise SessionError(str(path), "arrays", f"expected an .npz name in the same folder or null, got {npz!r}")
    return decode_value(doc["value"], path.parent, str(path), npz)


def decode_value(tree: Any, folder: Path, json_label: str, npz_name: str | None) -> Any:
    """Decode a JSON tree whose arrays live in ``folder/npz_name`` and side files in ``folder``."""
    npz_label = str(Path(json_label).parent / (npz_name or "arrays.npz"))
    npz = None
    if npz_name:
        try:
            npz = np.load(folder / npz_name, allow_pickle=False)
        except FileNotFoundError:
            raise SessionError(npz_label, "(file)", "array file is missing") from None
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise SessionError(npz_label, "(file)", f"not a readable .npz: {e}") from None

    def arrays(key: str) -> np.ndarray:
        """One array of the npz; KeyError when absent, as the decoder expects."""
        if npz is None or key not in npz.files:
            raise KeyError(key)
        try:
            return npz[key]
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise SessionError(npz_label, key, f"array unreadable: {e}") from None

    def read_file(name: str) -> bytes:
        """One side file of the folder."""
        return (folder / name).read_bytes()

    try:
        return codec.Decoder(json_label, arrays, npz_label, read_file).decode(tree)
    finally:
        if npz is not None:
            npz.close()
