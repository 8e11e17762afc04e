"""The context every stage is called with: progress reporting and cancellation."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable


class Cancelled(Exception):
    """Raised inside a stage when its context has been cancelled."""


ProgressFn = Callable[[float, str], None]


def _no_progress(fraction: float, text: str) -> None:
    return None


@dataclass
class StageContext:
    """Carries `progress(fraction, text)` and `cancelled()` into a stage.

    A stage calls `progress` with a fraction in [0, 1] of its own work and a short text, and calls
    `check()` (or `cancelled()`) between units of work so that a user can stop it.
    """

    on_progress: ProgressFn = _no_progress
    cancel_event: threading.Event = field(default_factory=threading.Event)

    def progress(self, fraction: float, text: str = "") -> None:
        """Report `fraction` (clipped to [0, 1]) of this stage's work done, with a short text."""
        self.on_progress(min(max(float(fraction), 0.0), 1.0), text)

    def cancelled(self) -> bool:
        """Whether the user asked to stop."""
        return self.cancel_event.is_set()

    def check(self) -> None:
        """Raise `Cancelled` if the user asked to stop."""
        if self.cancel_event.is_set():
            raise Cancelled("cancelled by the user")

    def sub(self, start: float, end: float) -> "StageContext":
        """A context whose progress maps [0, 1] onto [start, end] of this one."""
        parent = self

        def forward(fraction: float, text: str) -> None:
            parent.progress(start + (end - start) * fraction, text)

        return StageContext(on_progress=forward, cancel_event=self.cancel_event)
