"""Progress on the terminal for long headless work (stderr, so stdout stays parseable)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

from pipeline.core.types import STAGE_TITLES, STAGES


class TerminalProgress:
    """Prints one updating line per stage on a TTY, or throttled lines otherwise.

    Args:
        stream: where to write (stderr by default).
        quiet: print nothing.
        min_interval_s: on a non-TTY, the least time between two lines of the same stage.
    """

    def __init__(self, stream: TextIO | None = None, *, quiet: bool = False, min_interval_s: float = 1.0) -> None:
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.min_interval_s = min_interval_s
        self.stage = ""
        self._last = 0.0
        self._prefix = ""

    def begin(self, stage: str, prefix: str = "") -> None:
        """Start the progress line of `stage` (the prefix goes before every line)."""
        self.stage = stage
        self._prefix = prefix
        self._last = 0.0

    def __call__(self, fraction: float, text: str) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if not self.tty and now - self._last < self.min_interval_s and fraction < 1.0:
            return
        self._last = now
        idx = STAGES.index(self.stage) + 1 if self.stage in STAGES else 0
        title = STAGE_TITLES.get(self.stage, self.stage)
        bar = "#" * int(fraction * 20)
        line = f"{self._prefix}[{idx:2d}/{len(STAGES)}] {title:<18} [{bar:<20}] {fraction * 100:3.0f}% {text}"
        if self.tty:
            self.stream.write("\r\033[K" + line[:160])
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def end(self, line: str) -> None:
        """End the stage's progress with a final line."""
        if self.quiet:
            return
        if self.tty:
            self.stream.write("\r\033[K")
        self.stream.write(line + "\n")
        self.stream.flush()
