"""The one store object of the app: the open session's Trial, a worker thread, per-client state.

Callbacks never run a stage themselves: they ask `AppState` to `submit` a job, which a single worker
thread runs off the callback thread, one job at a time, cancellable. Whenever something changes the
store tells its listeners (`subscribe`), and the panels redraw from the store.

Shared between browsers: the session data (trial outputs, stage records). Per browser: a
`ClientState` (selected rollout, frame, playback) keyed by viser's client id.
"""

from __future__ import annotations

import queue
import shlex
import threading
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from emboalign_viz.app.program_edits import apply_edit
from emboalign_viz.runner import SessionRecorder
from pipeline.core.context import StageContext
from pipeline.core.types import STAGE_TITLES, STAGES
from pipeline.execute import is_judged
from pipeline.graph import StageRecord, Trial
from pipeline.graph.engine import error_sentence

# What a listener is told changed: "stages" (records, running stage, progress), "outputs" (a stage
# produced a new output: panels that show data redraw) or "closed".
Listener = Callable[[str], None]

JOBS = ("next", "all", "rerun_from", "stage")
SPEEDS: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)


@dataclass
class ClientState:
    """What one browser looks at; never shared with another browser."""

    client_id: int
    rollout: int | None = None  # selected rollout index; None = the accepted (or first) one
    frame: int = 0
    playing: bool = False
    speed: float = 1.0  # playback speed, one of SPEEDS
    frame_accum: float = 0.0  # fractional frames advanced by playback


@dataclass(frozen=True)
class StageRow:
    """One row of the stage bar, as shown."""

    stage: str
    title: str
    state: str  # one of pipeline.graph.STATES
    backend: str
    note: str
    error: str | None
    duration_s: float
    progress: float | None  # 0..1 while running, else None
    progress_text: str = ""


class AppState:
    """Owns the open session's mutable state. Thread-safe; every method may be called from any thread.

    Args:
        trial: the stage graph of the open session.
        session: the `emboalign_viz.store.Session` its outputs are stored in (None: not stored).
        recording: where Rerun logging of newly run stages goes: "primary" (the session's
            recording.rrd, created or overwritten), "extra" (a new recording-app-*.rrd beside an
            existing recording.rrd, merged with it in the viewer by recording id) or None.
    """

    def __init__(self, trial: Trial, session=None, *, recording: str | None = None) -> None:
        self.trial = trial
        self.session = session
        self._lock = threading.RLock()
        self._listeners: list[Listener] = []
        self._clients: dict[int, ClientState] = {}
        self._jobs: "queue.Queue[tuple[str, str | None] | None]" = queue.Queue()
        self._busy = False
        self._running: str | None = None
        self._progress: tuple[float, str] = (0.0, "")
        self._cancel = threading.Event()
        self._last_progress_push = 0.0
        self._recording_mode = recording
        self._rec = None
        self._recording_files: list[str] = []
        self._closed = False
        self.last_error: str | None = None
        self.last_costs_push: float | None = None  # perf_counter() when the last selection's costs were pushed
        self.edit_results: list = []  # program_edits.EditResult of every applied edit, oldest first
        self._recorder = None
        if session is not None:
            self._recorder = SessionRecorder(trial, session, None)
            trial.on_record = self._on_record
        self._worker = threading.Thread(target=self._work, name="emboalign-stage-worker", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ listeners

    def subscribe(self, listener: Listener) -> Callable[[], None]:
        """Call `listener(kind)` on every change; returns a function that unsubscribes it."""
        with self._lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return unsubscribe

    def _notify(self, kind: str) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn(kind)
            except Exception as e:  # a broken panel must not stop the worker or other clients
                self.last_error = f"listener failed: {type(e).__name__}: {e}"

    # ------------------------------------------------------------------ per-client state

    def client(self, client_id: int) -> ClientState:
        """The state of one browser (created on first use)."""
        with self._lock:
            cs = self._clients.get(client_id)
            if cs is None:
                cs = self._clients[client_id] = ClientState(client_id)
            return cs

    def drop_client(self, client_id: int) -> None:
        """Forget the state of a browser that left."""
        with self._lock:
            self._clients.pop(client_id, None)

    def clients(self) -> list[ClientState]:
        """The state of every browser seen so far."""
        with self._lock:
            return list(self._clients.values())

    # ------------------------------------------------------------------ reading the trial

    @property
    def busy(self) -> bool:
        """Whether a job runs or waits."""
        with self._lock:
            return self._busy

    @property
    def running_stage(self) -> str | None:
        """The stage the worker runs now, or None."""
        with self._lock:
            return self._running

    def rows(self) -> list[StageRow]:
        """Every stage with its state now (a running stage shows 'running' and its progress)."""
        with self._lock:
            running, (frac, text) = self._running, self._progress
        out = []
        for s in STAGES:
            rec = self.trial.records.get(s)
            state = "running" if s == running else self.trial.state(s)
            note = rec.note if rec is not None else ""
            if state == "not-run":  # say before it runs what it will lack
                missing = self.trial.missing_input(s)
                if missing:
                    state, note = "needs-input", missing
            out.append(StageRow(
                stage=s, title=STAGE_TITLES[s], state=state,
                backend=rec.backend if rec is not None else "",
                note=note,
                error=rec.error if rec is not None and state == "failed" else None,
                duration_s=rec.duration_s if rec is not None else 0.0,
                progress=frac if s == running else None,
                progress_text=text if s == running else "",
            ))
        return out

    def output(self, stage: str) -> Any:
        """A stage's output if the stage is up to date (done or reused), else None."""
        if self.trial.state(stage) in ("done", "reused"):
            return self.trial.outputs.get(stage)
        return None

    def n_frames(self) -> int:
        """Frames per rollout: of the stored rollouts once they exist, else the configured T."""
        rs = self.output("rollouts")
        if rs is not None and rs.count:
            return int(rs.rollouts[0].frames.shape[0])
        return int(self.trial.config.n_frames)

    def default_rollout(self) -> int | None:
        """The accepted rollout, else the most plausible, else 0 once rollouts exist."""
        sel = self.output("selection")
        if sel is not None and sel.selection.accepted is not None:
            return int(sel.selection.accepted)
        scores = self.output("plausibility")
        if scores is not None and len(scores.plausibility.s_vis):
            return int(np.argmin(scores.plausibility.s_vis))
        rs = self.output("rollouts")
        return 0 if rs is not None and rs.count else None

    def selected_rollout(self, client_id: int) -> int | None:
        """The rollout this browser selected if it exists, else `default_rollout`."""
        cs = self.client(client_id)
        rs = self.output("rollouts")
        if cs.rollout is not None and rs is not None and 0 <= cs.rollout < rs.count:
            return cs.rollout
        return self.default_rollout()

    def recording_command(self) -> str | None:
        """The shell command that opens this session's Rerun recording(s), or None if there is none."""
        if self.session is None:
            return None
        files = []
        main = self.session.path / "recording.rrd"
        if main.exists() or self._recording_mode == "primary":
            files.append(str(main))
        files += [str(self.session.path / f) for f in self._recording_files if f != "recording.rrd"]
        if not files:
            return None
        return "rerun " + " ".join(shlex.quote(f) for f in files)

    # ------------------------------------------------------------------ jobs

    def submit(self, job: str, stage: str | None = None) -> tuple[bool, str]:
        """Queue a job for the worker: "next", "all", "rerun_from" (needs stage) or "stage" (one stage).

        Returns (accepted, message). Only one job runs or waits at a time: while the worker is busy,
        further jobs are refused with a message saying so (cancel first).
        """
        if job not in JOBS:
            raise ValueError(f"job: expected one of {JOBS}, got {job!r}")
        if job in ("rerun_from", "stage") and stage not in STAGES:
            raise ValueError(f"stage: expected one of {', '.join(STAGES)}, got {stage!r}")
        with self._lock:
            if self._closed:
                return False, "the session is closed"
            if self._busy:
                return False, f"busy: {self._running or 'a job'} is running; press Cancel or wait"
            if job == "next" and self.trial.next_stage() is None:
                return False, "every stage is up to date"
            self._busy = True
            self._cancel = threading.Event()
        self._jobs.put((job, stage))
        self._notify("stages")
        return True, f"queued {job}" + (f" from {stage}" if stage else "")

    def submit_edit(self, label: str, edit: Callable[[], Any]) -> tuple[bool, str]:
        """Queue an edit of the session data (e.g. `Trial.set_keypoints`) to run on the worker thread.

        It runs between stages, never beside one, and listeners are told "outputs" after it; an
        exception it raises is kept in `last_error`. Refused like `submit` while the worker is busy.
        """
        with self._lock:
            if self._closed:
                return False, "the session is closed"
            if self._busy:
                return False, f"busy: {self._running or 'a job'} is running; press Cancel or wait"
            self._busy = True
            self._cancel = threading.Event()
        self._jobs.put(("edit", edit))
        self._notify("stages")
        return True, f"queued {label}"

    def changed(self, kind: str) -> None:
        """Tell every listener that `kind` changed (data kept beside the trial, e.g. "annotations")."""
        self._notify(kind)

    def cancel(self) -> bool:
        """Ask the running stage to stop at its next check; False if nothing runs."""
        with self._lock:
            if not self._busy:
                return False
            self._cancel.set()
            return True

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until no job runs (tests and the CLI use this); False on time-out."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if not self.busy:
                return True
            time.sleep(0.01)
        return False

    def _work(self) -> None:
        while True:
            item = self._jobs.get()
            if item is None:
                return
            job, stage = item
            try:
                self._ensure_recording()
                if job == "next":
                    s = self.trial.next_stage()
                    if s is not None:
                        self._run_one(s)
                elif job == "stage":
                    self._run_one(stage)
                elif job == "edit":
                    stage()
                    self._notify("outputs")
                elif job == "program_edit":
                    self._run_program_edit(stage)
                else:
                    if job == "rerun_from":
                        # Forget `stage` and what follows; everything before it is reused (and says so).
                        for s in STAGES[STAGES.index(stage):]:
                            self.trial.records.pop(s, None)
                    for s in STAGES:
                        rec = self._run_one(s)
                        if rec.state in ("failed", "cancelled", "needs-input") or self._cancel.is_set():
                            break
            except Exception as e:  # never let the worker die: the error is shown, the app goes on
                self.last_error = error_sentence(job, e, what="This action")
            finally:
                with self._lock:
                    self._busy = not self._jobs.empty()  # program edits queue up behind each other
                    self._running = None
                self._notify("stages")

    def submit_program_edit(self, edit) -> tuple[bool, str]:
        """Queue a constraint-program / eps / lambda edit (`program_edits.ProgramEdit`).

        Unlike `submit`, an edit is never refused while the worker is busy: edits from several
        browsers queue and apply in order, each a version of its own (none is lost), the last one
        applied active. Listeners are told "program" once it is applied (`edit_results[-1]`).
        """
        with self._lock:
            if self._closed:
                return False, "the session is closed"
            self._busy = True
            self._jobs.put(("program_edit", edit))
        self._notify("stages")
        return True, "queued the edit"

    def _run_program_edit(self, edit) -> None:
        with self._lock:
            self._cancel = threading.Event()
        self.last_costs_push = None
        result = apply_edit(self.trial, edit, self._run_one)
        if self.last_costs_push is not None:  # when the panels had the new costs (before saving them)
            result = replace(result, costs_pushed_s=self.last_costs_push - edit.submitted)
        if self.session is not None and self.trial.config.to_dict() != self.session.manifest.get("config"):
            try:  # eps / lambda edits persist, so a reopened session and the report see the same parameters
                self.session.set_config(self.trial.config)
            except Exception as e:
                self.last_error = "saving the edited parameters failed: " + error_sentence("edit", e, what="Saving")
        with self._lock:
            self.edit_results.append(result)
        self._notify("program")

    def _run_one(self, stage: str) -> StageRecord:
        with self._lock:
            self._running = stage
            self._progress = (0.0, "")
        self._notify("stages")
        ctx = StageContext(on_progress=self._on_progress, cancel_event=self._cancel)
        rec = self.trial.run_stage(stage, ctx)
        with self._lock:
            self._running = None
        if stage == "rollouts" and rec.state == "done" and self.session is not None:
            priv = getattr(self.trial, "sim_private", None)
            if priv is not None and hasattr(priv, "to_dict"):
                self.session.save_eval_only("sim_private", priv.to_dict())
        if stage == "execute" and rec.state == "done" and self.session is not None:
            ex = self.trial.outputs.get("execute")
            if ex is not None and is_judged(ex.verdict):
                self.session.add_verdict(ex.verdict)
        self._notify("outputs")
        return rec

    def _on_progress(self, fraction: float, text: str) -> None:
        with self._lock:
            self._progress = (fraction, text)
        now = time.monotonic()
        if now - self._last_progress_push > 0.1:  # at most 10 redraws a second
            self._last_progress_push = now
            self._notify("stages")

    def _on_record(self, record: StageRecord, output: Any) -> None:
        if record.stage == "selection" and record.state == "done":
            # The new costs go to the browsers first; saving and logging them follows.
            self._notify("costs")
            self.last_costs_push = time.perf_counter()
        if self._recorder is not None:
            self._recorder.rec = self._rec
            try:
                self._recorder(record, output)
            except Exception as e:  # a store/log failure is shown; the trial keeps its output
                self.last_error = f"saving {record.stage} failed: " + error_sentence(record.stage, e, what="Saving")

    def _ensure_recording(self) -> None:
        if self._rec is not None or self.session is None or self._recording_mode is None:
            return
        from emboalign_viz import rerun_log  # heavy: rerun loads only once a stage runs with a recording

        if self._recording_mode == "primary":
            name = "recording.rrd"
        else:
            name = f"recording-app-{time.strftime('%Y%m%d-%H%M%S')}.rrd"
        self._rec = rerun_log.open_recording(self.session.path / name, self.session.session_id)
        self._recording_files.append(name)

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Cancel and stop the worker, close the Rerun file and the trial's sandbox."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._cancel.set()
        self._jobs.put(None)
        self._worker.join(timeout=30)
        if self._rec is not None:
            from emboalign_viz import rerun_log  # heavy: rerun, loaded only when a recording was opened

            rerun_log.close_recording(self._rec)
            if self._recording_mode == "primary" and self.session is not None:
                self.session.set_recording()
            self._rec = None
        self.trial.close()
        self._notify("closed")
