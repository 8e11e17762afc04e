"""Field checks the annotation store's rows share (labels and bookmarks): each raises the row type's own
error, which names the field and what was expected."""

from __future__ import annotations

from typing import Any, Callable

Raise = Callable[[str, str], Exception]  # (field, message) -> the error to raise


class FieldError(ValueError):
    """A bad field of a stored row: ``field`` names it, the message says what was expected."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def check_optional_int(error: Raise, name: str, value: Any, minimum: int) -> None:
    """`value` is None or an integer (not a bool) >= minimum."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise error(name, f"expected an integer >= {minimum} or None, got {value!r}")
    if value < minimum:
        raise error(name, f"expected an integer >= {minimum} or None, got {value}")


def check_owner(error: Raise, session_id: Any, author: Any, what: str) -> None:
    """A non-empty session id and author (`what`: "an annotation", "a bookmark")."""
    if not isinstance(session_id, str) or not session_id.strip():
        raise error("session_id", "expected a non-empty session id")
    if not isinstance(author, str) or not author.strip():
        raise error("author", f"{what} needs an author (a non-empty name)")


def check_moment(error: Raise, rollout: Any, frame: Any, constraint_version: Any) -> None:
    """The rollout and frame a row is about (>= 0 or None) and the constraint version (>= 1 or None)."""
    check_optional_int(error, "rollout", rollout, 0)
    check_optional_int(error, "frame", frame, 0)
    check_optional_int(error, "constraint_version", constraint_version, 1)
