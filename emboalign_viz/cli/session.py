"""`emboalign-viz session validate | list`: sessions on disk."""

from __future__ import annotations

import json
import sys

from emboalign_viz.cli.common import json_default
from emboalign_viz.runner import resolve_store
from emboalign_viz.store import SessionStore, validate_main


def cmd_session(args) -> int:
    """Check one session directory against the schema, or list a store's sessions as JSON lines.

    The listing marks a corrupt or invalid session with its ``error`` (the first problem `session validate`
    would report); a store root that is a file is a SessionError (exit 2).
    """
    if args.session == "validate":
        return validate_main(args.dir, out=lambda line: sys.stdout.write(line + "\n"))
    store = SessionStore(resolve_store(args.store))
    for row in store.list(include_corrupt=True):
        sys.stdout.write(json.dumps(row.to_dict(), default=json_default) + "\n")
    return 0
