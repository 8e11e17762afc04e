"""The session schema: errors, the manifest's machine-readable schema, and a small validator.

The written-down form of everything here is ``docs/session-format.md``; keep the two in step and
bump ``SCHEMA_VERSION`` for any change a reader of an older version would misread. The schema
dictionaries use a small subset of JSON Schema (``type``, ``enum``, ``const``, ``minimum``,
``pattern``, ``format: date-time``, ``properties``, ``required``, ``items``,
``additionalProperties``) checked by ``check`` below, so no ``jsonschema`` package is needed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from pipeline.core.types import STAGES

SCHEMA_NAME = "emboalign-viz/session"
SCHEMA_VERSION = 1
OUTPUT_SCHEMA_NAME = "emboalign-viz/stage-output"

STATES: tuple[str, ...] = ("done", "failed", "not-run")
ORIGINS: tuple[str, ...] = ("run", "edit", "import")
VERDICT_SOURCES: tuple[str, ...] = ("kinematic-sim", "simulated-controller", "real-robot", "human")
SESSION_ID_PATTERN = r"^[0-9]{8}-[0-9]{6}-[a-z0-9][a-z0-9-]*-s[0-9]+-[0-9a-f]{4}$"
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]*$"


class SessionError(Exception):
    """A session on disk is unreadable or inconsistent; names the file, the field and what was expected."""

    def __init__(self, file: str, field: str, message: str) -> None:
        self.file = str(file)
        self.field = field
        self.message = message
        super().__init__(f"{self.file}: {field}: {message}")


@dataclass(frozen=True)
class Problem:
    """One finding of `validate_session`."""

    file: str
    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.field}: {self.message}"


RECORD_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": [
        "version", "state", "backend", "params", "started", "duration_s",
        "inputs", "error", "type", "files", "origin", "note", "summary",
    ],
    "properties": {
        "version": {"type": "integer", "minimum": 1},
        "state": {"enum": list(STATES)},
        "backend": {"type": "string"},
        "params": {"type": "object"},
        "started": {"type": "string", "format": "date-time"},
        "duration_s": {"type": "number", "minimum": 0},
        "inputs": {"type": ["string", "null"]},
        "error": {"type": ["string", "null"]},
        "type": {"type": ["string", "null"]},
        "files": {"type": "array", "items": {"type": "string"}},
        "origin": {"enum": list(ORIGINS)},
        "note": {"type": "string"},
        "summary": {"type": "object"},
    },
}

VERDICT_ENTRY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["index", "source", "success", "reason", "recorded", "file"],
    "properties": {
        "index": {"type": "integer", "minimum": 1},
        "source": {"enum": list(VERDICT_SOURCES)},
        "success": {"type": "boolean"},
        "reason": {"type": "string"},
        "recorded": {"type": "string", "format": "date-time"},
        "file": {"type": "string"},
        "author": {"type": "string"},
        "trajectory_version": {"type": ["integer", "null"]},
    },
}

MANIFEST_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": [
        "schema", "schema_version", "session_id", "created", "instruction", "task", "tags",
        "config", "camera_framed", "stages", "verdicts", "eval_only", "recording", "pipeline_version",
    ],
    "properties": {
        "schema": {"const": SCHEMA_NAME},
        "schema_version": {"type": "integer", "minimum": 1},
        "session_id": {"type": "string", "pattern": SESSION_ID_PATTERN},
        "created": {"type": "string", "format": "date-time"},
        "instruction": {"type": "string"},
        "task": {"type": ["string", "null"]},
        "tags": {"type": "array", "items": {"type": "string"}},
        "config": {"type": "object"},
        "config_initial": {"type": "object"},
        "backends": {"type": "object"},
        "camera_framed": {"type": "boolean"},
        "stages": {
            "type": "object",
            "required": list(STAGES),
            "properties": {s: {"type": "array", "items": RECORD_SCHEMA} for s in STAGES},
            "additionalProperties": False,
        },
        "verdicts": {"type": "array", "items": VERDICT_ENTRY_SCHEMA},
        "eval_only": {"type": "array", "items": {"type": "string", "pattern": NAME_PATTERN}},
        "recording": {"type": ["string", "null"]},
        "pipeline_version": {"type": "string"},
    },
}

_JSON_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}


def json_type_name(value: Any) -> str:
    """The JSON type name of a decoded JSON value."""
    for name in ("null", "boolean", "integer", "number", "string", "array", "object"):
        if _JSON_TYPES[name](value):
            return name
    return type(value).__name__


def check(value: Any, schema: dict[str, Any], path: str = "") -> list[tuple[str, str]]:
    """Check a decoded JSON value against a schema of the subset above.

    Returns:
        (field path, message) pairs; empty when the value conforms.
    """
    out: list[tuple[str, str]] = []
    here = path or "(top level)"
    if "const" in schema and value != schema["const"]:
        return [(here, f"expected {schema['const']!r}, got {value!r}")]
    if "enum" in schema and value not in schema["enum"]:
        return [(here, f"expected one of {schema['enum']}, got {value!r}")]
    if "type" in schema:
        allowed = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_JSON_TYPES[t](value) for t in allowed):
            return [(here, f"expected {' or '.join(allowed)}, got {json_type_name(value)}")]
    if "minimum" in schema and _JSON_TYPES["number"](value) and value < schema["minimum"]:
        out.append((here, f"expected >= {schema['minimum']}, got {value}"))
    if isinstance(value, str):
        if "pattern" in schema and not re.match(schema["pattern"], value):
            out.append((here, f"expected a string matching {schema['pattern']}, got {value!r}"))
        if schema.get("format") == "date-time":
            try:
                datetime.fromisoformat(value)
            except ValueError:
                out.append((here, f"expected an ISO 8601 date-time, got {value!r}"))
    if isinstance(value, dict):
        for key in schema.get("required", []):
            if key not in value:
                out.append((f"{path}.{key}" if path else key, "required field is missing"))
        props = schema.get("properties", {})
        for key, sub in value.items():
            sub_path = f"{path}.{key}" if path else key
            if key in props:
                out.extend(check(sub, props[key], sub_path))
            elif schema.get("additionalProperties", True) is False:
                out.append((sub_path, f"unknown field; expected one of {sorted(props)}"))
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            out.extend(check(item, schema["items"], f"{path}[{i}]"))
    return out


def check_manifest(manifest: Any, file: str = "manifest.json") -> list[Problem]:
    """Problems of a decoded manifest; a schema version from the future is reported alone."""
    if isinstance(manifest, dict):
        version = manifest.get("schema_version")
        if isinstance(version, int) and not isinstance(version, bool) and version > SCHEMA_VERSION:
            return [
                Problem(
                    file,
                    "schema_version",
                    f"version {version} is newer than this emboalign-viz reads (<= {SCHEMA_VERSION}); "
                    "upgrade emboalign-viz to open this session",
                )
            ]
    problems = [Problem(file, f, m) for f, m in check(manifest, MANIFEST_SCHEMA)]
    if isinstance(manifest, dict) and isinstance(manifest.get("stages"), dict):
        for stage, records in manifest["stages"].items():
            if not isinstance(records, list):
                continue
            versions = [r.get("version") for r in records if isinstance(r, dict)]
            if versions != sorted(set(v for v in versions if isinstance(v, int))):
                problems.append(
                    Problem(file, f"stages.{stage}", f"versions should be unique and increasing, got {versions}")
                )
    return problems
