"""`emboalign-viz session validate`: check a session directory against its schema and its files.

Every problem is reported as FILE: FIELD: message (`emboalign_viz.store.schema.Problem`), a file inside
the session named relative to its directory, so a broken session can be repaired by hand
(``docs/session-format.md`` describes every field).

Besides the schema, the stored arrays are checked against what the manifest and the observation say
(`emboalign_viz.store.consistency`: a depth map the size of the RGB image, ...), and the Rerun
recording's header is read with Rerun's own reader. `quick_problems` is the cheap part of this (the
observation and the recording) that `SessionStore.list` runs on every session.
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
    problems.extend(recording_problems(path, manifest))
    try:
        session.config
    except SessionError as e:
        problems.append(Problem(label, e.field, e.message))
    return problems


def recording_problems(path: Path, manifest: dict[str, Any]) -> list[Problem]:
    """The recording the manifest names: present, and its header readable by Rerun's own reader."""
    rel = manifest.get("recording")
    if not rel:
        return []
    if not (path / rel).is_file():
        return [Problem(MANIFEST, "recording", f"names {rel}, which is missing")]
    import rerun as rr  # heavy: rerun-sdk loads only when a session names a recording

    try:
        rr.chunk.RrdReader(path / rel).recordings()
    except (RuntimeError, OSError, ValueError) as e:
        return [Problem(rel, "(header)", f"not a readable Rerun recording (expected an .rrd file with an "
                                         f"\"RRF2\" header): {e}")]
    return []


# Results of `quick_problems` by session path, kept while the files they read are unchanged (the app
# lists the store often; decoding an observation costs tens of milliseconds).
_QUICK: dict[Path, tuple[tuple, list[Problem]]] = {}
_QUICK_MAX = 4096


def quick_problems(session: Session) -> list[Problem]:
    """The cheap checks of a session that opened: its newest observation loads (and its arrays agree with
    each other) and its recording's header is readable. `SessionStore.list` marks a session that fails them."""
    obs = session.latest_record("observation", "done")
    files = [session.path / MANIFEST, *(session.path / f for f in (obs.files if obs else ()))]
    if session.manifest.get("recording"):
        files.append(session.path / session.manifest["recording"])
    stamp = tuple(_stamp(f) for f in files)
    hit = _QUICK.get(session.path)
    if hit is not None and hit[0] == stamp:
        return list(hit[1])
    problems: list[Problem] = []
    if obs is not None:
        problems.extend(_try_load(session.path, lambda: session.load_output("observation")))
    problems.extend(recording_problems(session.path, session.manifest))
    if len(_QUICK) >= _QUICK_MAX:
        _QUICK.clear()
    _QUICK[session.path] = (stamp, list(problems))
    return problems


def _stamp(path: Path) -> tuple[int, int] | None:
    """(mtime in ns, size) of a file, None when it is missing."""
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size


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
