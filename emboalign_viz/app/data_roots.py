"""Which folders on the server the page may read from: the session store and every `--data-root DIR`.

The scene setup loads rollout videos, their depth files and ReKep folders from paths the browser
types. A path is resolved first (`~`, `..` and every symlink, the way the operating system will follow
them) and only then checked against the allowed roots, themselves resolved; so neither `..` nor a
symlink inside a root can lead out of it. A refused path raises `PathNotAllowed`, whose message names
the path as typed, where it leads, and the allowed roots.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path


class PathNotAllowed(ValueError):
    """A path from the page that is not under an allowed root (or not a usable path at all)."""


def _resolved(p: str | os.PathLike) -> Path:
    return Path(os.path.expanduser(str(p))).resolve()


@dataclass(frozen=True)
class DataRoots:
    """The allowed roots, resolved, in the order given (duplicates dropped)."""

    roots: tuple[Path, ...]

    @staticmethod
    def of(paths: Iterable[str | os.PathLike | None]) -> DataRoots:
        """Roots from paths (None entries are skipped); each is resolved now."""
        out: list[Path] = []
        for p in paths:
            if p is None or str(p) == "":
                continue
            r = _resolved(p)
            if r not in out:
                out.append(r)
        return DataRoots(tuple(out))

    def describe(self) -> str:
        """The roots as one line (what the refusals and the panel show)."""
        return ", ".join(f"`{r}`" for r in self.roots) if self.roots else "(none)"

    def check(self, path: str | os.PathLike, what: str = "path") -> Path:
        """The resolved `path` if it lies under an allowed root; else raise `PathNotAllowed`.

        Args:
            path: what the page sent (absolute, or relative to the server's working directory).
            what: what the path is for ("rollout videos"), for the message.
        """
        text = str(path).strip()
        if not text:
            raise PathNotAllowed(f"{what}: no path given; type a folder under one of the allowed roots: "
                                 f"{self.describe()}")
        if "\x00" in text:
            raise PathNotAllowed(f"{what}: the path holds a NUL character")
        try:
            real = _resolved(text)
        except (OSError, RuntimeError) as e:  # a symlink loop, an unreadable parent
            raise PathNotAllowed(f"{what}: `{text}` cannot be resolved ({e})") from None
        for root in self.roots:
            if real == root or root in real.parents:
                return real
        leads = "" if str(real) == text else f" (it leads to `{real}`)"
        raise PathNotAllowed(f"{what}: `{text}`{leads} is outside the allowed roots {self.describe()}. "
                             "Put the files under the session store or start the app with --data-root DIR.")
