"""`emboalign-viz session validate`: check a session directory against its schema and its files.

Every problem is reported as FILE: FIELD: message (`emboalign_viz.store.schema.Problem`), a file inside
the session named relative to its directory, so a broken session can be repaired by hand
(``docs/session-format.md`` describes every field).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

from emboalign_viz.store.atomic import read_json
from emboalign_viz.store.schema import SCHEMA_NAME, SCHEMA_VERSION, Problem, SessionError, check_manifest
from emboalign_viz.store.session import MANIFEST, Session
from pipeline.core.types import STAGES


def validate_session(path: Path | str) -> list[Problem]:
    """Check a session directory: the manifest against the schema, and that every referenced file loads."""
    path = Path(path)
    label = MANIFEST
    try:
        manifest = read_json(path / MANIFEST, label)
    except SessionError as e:
        return [Problem(e.file, e.field, e.message)]
    problems = check_manifest(manifest, label)
    if problems:
        return problems
    session = Session(path, manifest)
    for stage in STAGES:
        for rec in session.records(stage):
            for f in rec.files:
                if not (path / f).is_file():
                    problems.append(Problem(f, "(file)", f"missing (listed by stages.{stage} v{rec.version})"))
            if rec.state == "done":
                problems.extend(_try_load(path, lambda: session.load_output(stage, rec.version)))
    for v in manifest["verdicts"]:
        problems.extend(_try_load(path, lambda: session.load_value(v["file"])))
    for name in manifest["eval_only"]:
        problems.extend(_try_load(path, lambda: session.load_eval_only(name)))
    if manifest["recording"] and not (path / manifest["recording"]).is_file():
        problems.append(Problem(label, "recording", f"names {manifest['recording']}, which is missing"))
    try:
        session.config
    except SessionError as e:
        problems.append(Problem(label, e.field, e.message))
    return problems


def _try_load(root: Path, fn: Callable[[], Any]) -> list[Problem]:
    """Run a loader; a SessionError becomes a Problem with its file relative to the session."""
    try:
        fn()
    except SessionError as e:
        file = e.file
        prefix = str(root) + os.sep
        return [Problem(file[len(prefix):] if file.startswith(prefix) else file, e.field, e.message)]
    except ValueError as e:
        return [Problem(MANIFEST, "(reference)", str(e))]
    return []


def validate_main(path: str | Path, out: Callable[[str], None] = print) -> int:
    """`emboalign-viz session validate DIR`: print each problem as FILE: FIELD: message; 0 valid, 1 invalid."""
    problems = validate_session(path)
    for p in problems:
        out(str(p))
    if not problems:
        out(f"{path}: valid ({SCHEMA_NAME} v{SCHEMA_VERSION})")
    return 1 if problems else 0
