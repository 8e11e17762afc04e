"""The session store: sessions on disk (one directory per trial) and the human annotations beside them.

- `SessionStore` (``sessions.py``): the store root, creating, opening and listing sessions;
- `Session` (``session.py``): one session's manifest, versioned stage outputs, verdicts and files;
- ``records.py``, ``values.py``, ``atomic.py``: manifest records, the files of one stored value, atomic IO;
- ``schema.py`` and ``codec.py``: the manifest schema and the lossless codec of pipeline values;
- `validate_session` (``validate.py``): `emboalign-viz session validate`;
- `AnnotationStore` (``annotations.py``): the append-only SQLite table of people's labels.

The on-disk formats are written down in ``docs/session-format.md`` and ``docs/annotations.md``.
"""

from emboalign_viz.store.annotations import (
    FAILURE_MODE_LABELS,
    FAILURE_MODES,
    OUTCOMES,
    Annotation,
    AnnotationError,
    AnnotationStore,
    annotation_context,
)
from emboalign_viz.store.records import SessionSummary, StageRecord
from emboalign_viz.store.schema import Problem, SessionError
from emboalign_viz.store.session import Session
from emboalign_viz.store.sessions import SessionStore, default_store_root
from emboalign_viz.store.validate import validate_main, validate_session

__all__ = [
    "FAILURE_MODES",
    "FAILURE_MODE_LABELS",
    "OUTCOMES",
    "Annotation",
    "AnnotationError",
    "AnnotationStore",
    "Problem",
    "Session",
    "SessionError",
    "SessionStore",
    "SessionSummary",
    "StageRecord",
    "annotation_context",
    "default_store_root",
    "validate_main",
    "validate_session",
]
