"""Caps on text that untrusted code can make arbitrarily long: error messages, reprs, names.

Read by both sides (flat by the worker, as `pipeline.constraints.sandbox.caps` by the host); it imports
nothing. A message over its cap keeps its head and ends in "... (truncated)", so that a constraint
failing with `assert False, "a" * (3 * 10**7)` costs a few KB on the wire and on the screen, not 30 MB.
"""

from __future__ import annotations

MESSAGE_CHARS = 2000  # an error message (per constraint), as the worker sends it and the parent keeps it
NAME_CHARS = 200  # a constraint's name or docstring where a report shows it
TRUNCATED = "... (truncated)"


def cap_text(text, limit: int = MESSAGE_CHARS) -> str:
    """`str(text)`, cut to at most `limit` characters with "... (truncated)" at the end when cut."""
    text = text if isinstance(text, str) else str(text)
    if len(text) <= limit:
        return text
    return text[: max(0, limit - len(TRUNCATED))] + TRUNCATED
