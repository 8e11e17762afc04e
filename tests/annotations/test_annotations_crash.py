"""Annotations survive a crash (issue 13, item 6): writer processes killed with SIGKILL at random moments,
two of them writing the same store at once, lose no committed row, and the file stays intact.

Each writer is a separate Python process using the project's `AnnotationStore`; after every `add` returns
(the row is committed) it prints the row id and what it wrote. The test kills one of the two live writers
at a random moment, starts another in its place, and at the end checks that every row a writer reported
is in the file with the content it wrote, that `PRAGMA integrity_check` says ok, and that two writers
left to finish wrote exactly what they were asked to.
"""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from emboalign_viz.store.annotations import DB_NAME, AnnotationStore

REPO = Path(__file__).resolve().parents[2]

WRITER = r"""
import sys
from emboalign_viz.store.annotations import Annotation, AnnotationStore, FAILURE_MODES

root, author, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])
store = AnnotationStore(root)
i = 0
while limit < 0 or i < limit:
    failed = i % 3 == 0
    row = store.add(Annotation(f"s{i % 7}", author, "failure" if failed else "success",
                               FAILURE_MODES[i % len(FAILURE_MODES)] if failed else None,
                               rollout=i % 5, frame=i, note=f"{author}#{i}"))
    print(row, i, flush=True)  # only after add returned: the row is committed
    if i % 10 == 9:
        store.current(f"s{i % 7}")  # readers run between the writes, as the app's panels do
    i += 1
"""


class Writer:
    """One writer process and the rows it reported as committed."""

    def __init__(self, root: Path, author: str, limit: int = -1) -> None:
        self.author = author
        env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        self.proc = subprocess.Popen([sys.executable, "-c", WRITER, str(root), author, str(limit)], cwd=REPO,
                                     env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.rows: list[tuple[int, int]] = []  # (row id, i) per committed row
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            parts = line.split()
            if len(parts) == 2 and line.endswith("\n"):  # a line cut by the kill reports nothing
                self.rows.append((int(parts[0]), int(parts[1])))

    def wait_for_rows(self, n: int, timeout: float = 30.0) -> None:
        """Until it has reported `n` committed rows (or exited, or `timeout` passed)."""
        end = time.monotonic() + timeout
        while len(self.rows) < n and self.proc.poll() is None and time.monotonic() < end:
            time.sleep(0.005)

    def kill(self) -> None:
        """SIGKILL: no cleanup, no rollback; whatever was mid-flight stays as it was."""
        self.proc.send_signal(signal.SIGKILL)
        self.finish()

    def finish(self, timeout: float = 60.0) -> int:
        """Wait for the process and its output; returns its exit code."""
        rc = self.proc.wait(timeout)
        self._reader.join(timeout)
        return rc


def _integrity(path: Path) -> str:
    with sqlite3.connect(path) as conn:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]


def crash_and_check(root: Path, kills: int, seed: int, finish_rows: int = 50) -> dict[str, int]:
    """Kill `kills` writers at random moments (two always running at once), then let two finish; check."""
    rng = random.Random(seed)
    done: list[Writer] = []
    live = [Writer(root, f"w{n}") for n in range(2)]
    made = 2
    for k in range(kills):
        victim = live.pop(rng.randrange(2))
        if rng.random() < 0.75:  # mid-writing: once it has committed a row, at a random moment after that
            victim.wait_for_rows(1)
            time.sleep(rng.uniform(0.0, 0.2))
        else:  # at any moment: while it starts, creates or migrates the file, or writes
            time.sleep(rng.uniform(0.0, 0.6))
        victim.kill()
        done.append(victim)
        live.append(Writer(root, f"w{made}"))
        made += 1
        if k % 5 == 4:
            assert _integrity(root / DB_NAME) == "ok"
    for w in live:
        w.kill()
        done.append(w)
    assert _integrity(root / DB_NAME) == "ok"
    finishers = [Writer(root, f"final{n}", limit=finish_rows) for n in range(2)]  # two at once, to the end
    for w in finishers:
        assert w.finish() == 0, w.proc.stderr.read()

    assert _integrity(root / DB_NAME) == "ok"
    by_id = {a.id: a for a in _all_rows(root)}
    reported = [(w.author, row, i) for w in done + finishers for row, i in w.rows]
    lost = [(a, row, i) for a, row, i in reported
            if row not in by_id or (by_id[row].author, by_id[row].note) != (a, f"{a}#{i}")]
    assert lost == [], f"{len(lost)} committed row(s) lost or changed, e.g. {lost[:3]}"
    assert len({row for _, row, _ in reported}) == len(reported)  # no row id was handed out twice
    for w in finishers:
        assert [i for _, i in w.rows] == list(range(finish_rows))
        assert sum(a.author == w.author for a in by_id.values()) == finish_rows
    return {"kills": kills + 2, "reported": len(reported), "rows": len(by_id),
            "killed_with_rows": sum(bool(w.rows) for w in done)}


def _all_rows(root: Path):
    store = AnnotationStore(root)
    out = []
    for sid in {f"s{n}" for n in range(7)}:
        out.extend(store.history(sid))
    return out


def test_kill_9_of_two_concurrent_writers_twenty_times_loses_no_committed_row(tmp_path):
    figures = crash_and_check(tmp_path, kills=20, seed=13)
    print(f"annotations crash test: {figures}")
    assert figures["killed_with_rows"] >= 15  # most kills hit a writer mid-writing


@pytest.mark.slow
def test_kill_9_a_hundred_times(tmp_path):
    figures = crash_and_check(tmp_path, kills=100, seed=7, finish_rows=200)
    print(f"annotations crash test (slow): {figures}")
