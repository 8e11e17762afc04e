"""The mechanics of the stage graph: states, reuse, staleness, skipping, versions and records.

`StageGraph` runs the stages of `STAGES` in order. A stage whose fingerprint is unchanged since it
last ran is reused (and says so); a stage whose upstream failed, was cancelled or was skipped is
skipped; a stage's failure is recorded, never raised. What a stage does is its subclass's
`_stage_<name>(ctx) -> (output, backend, note)` (`pipeline.graph.trial.Trial`), and what its
fingerprint hashes is the subclass's `_inputs()`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any, Callable

from pipeline.core.context import Cancelled, StageContext
from pipeline.core.types import STAGES
from pipeline.graph.records import UPSTREAM, GraphInputs, StageRecord, stage_fingerprint, stage_params

_log = logging.getLogger("emboalign.graph")


class NoRolloutAccepted(Exception):
    """Downstream stages are skipped: selection accepted nothing and no fallback was asked for."""


class NeedsInput(Exception):
    """The stage lacks an input it cannot make itself; the message says what is missing and what to do."""


def error_sentence(stage: str, e: BaseException, what: str | None = None) -> str:
    """A stage failure as the user reads it: the message as a sentence, without the exception's class name.

    Errors the stages raise on purpose (ValueError, RuntimeError, OSError and their kind) carry their own
    message. Anything else is a defect of the tool; it is said so, with the message, and the traceback
    goes to the log. `what` names the failing step in that case (default "The <stage> stage").
    """
    msg = str(e).strip()
    if isinstance(e, KeyError):
        msg = ""  # a KeyError's message is only the key's repr
    if not isinstance(e, (ValueError, RuntimeError, OSError, ArithmeticError)) or not msg:
        _log.error("stage %s failed", stage, exc_info=e)
        detail = f" ({msg})" if msg else ""
        return (f"{what or f'The {stage} stage'} stopped on an internal error of the tool{detail}. The traceback "
                f"is in the log; please report it with the session.")
    msg = msg[0].upper() + msg[1:]
    return msg if msg.endswith((".", "!", "?", ")")) else msg + "."


class StageGraph:
    """Stage outputs and records, and running the stages with reuse and invalidation.

    Args:
        on_record: called with (StageRecord, output) after every stage (output None unless done).
    """

    def __init__(self, on_record: Callable[[StageRecord, Any], None] | None = None) -> None:
        self.on_record = on_record
        self.outputs: dict[str, Any] = {}
        self.records: dict[str, StageRecord] = {}
        self._versions: dict[str, int] = {s: 0 for s in STAGES}
        self._fp_key: tuple | None = None  # what the memoised fingerprints were computed for
        self._fp_cache: dict[str, str] = {}

    def _inputs(self) -> GraphInputs:
        """Everything the stages' parameters are read from (the subclass knows)."""
        raise NotImplementedError

    def missing_input(self, stage: str) -> str | None:
        """What `stage` lacks to run, as a sentence (None: nothing); the subclass knows."""
        return None

    def state(self, stage: str) -> str:
        """The stage's state now: a stage whose inputs changed since it ran is 'stale'."""
        rec = self.records.get(stage)
        if rec is None:
            return "not-run"
        if rec.state in ("done", "reused") and rec.fingerprint != self.fingerprint(stage):
            return "stale"
        return rec.state

    def next_stage(self) -> str | None:
        """The first stage that is not up to date, or None when every stage is."""
        for s in STAGES:
            if self.state(s) not in ("done", "reused", "skipped"):
                return s  # not run, stale, failed, cancelled or needing input: that one is next
            if self.state(s) == "skipped" and self.records[s].fingerprint != self.fingerprint(s):
                return s
        return None

    def run_next(self, ctx: StageContext | None = None) -> StageRecord | None:
        """Run the next stage that is not up to date; None when every stage is."""
        s = self.next_stage()
        return None if s is None else self.run_stage(s, ctx)

    def run_all(self, ctx: StageContext | None = None, *, until: str | None = None) -> list[StageRecord]:
        """Run every stage in order (reusing what is up to date); stop after `until` if given."""
        ctx = ctx or StageContext()
        out = []
        for i, s in enumerate(STAGES):
            rec = self.run_stage(s, ctx.sub(i / len(STAGES), (i + 1) / len(STAGES)))
            out.append(rec)
            if rec.state in ("failed", "cancelled", "needs-input") or s == until:
                break
        return out

    def rerun_from(self, stage: str, ctx: StageContext | None = None) -> list[StageRecord]:
        """Force `stage` and everything after it to run again."""
        idx = STAGES.index(stage)
        for s in STAGES[idx:]:
            self.records.pop(s, None)
        return self.run_all(ctx)

    def stage_params(self, stage: str) -> dict[str, Any]:
        """The stage's parameters as its record shows them (and its fingerprint hashes them)."""
        return stage_params(stage, self._inputs())

    def fingerprint(self, stage: str) -> str:
        """Hash of the stage's parameters and its upstream fingerprints (what decides reuse and staleness).

        Memoised on everything `stage_params` reads (`GraphInputs`) and the current program, so the
        UI can ask for every stage's state often.
        """
        inputs = self._inputs()
        program = self.outputs.get("constraints")
        key = (inputs, id(program))
        if key != self._fp_key:
            self._fp_key, self._fp_cache = key, {}
        fp = self._fp_cache.get(stage)
        if fp is None:
            up = {u: self.fingerprint(u) for u in UPSTREAM[stage]}
            if stage == "constraints" and program is not None:
                up["program_version"] = program.version
            fp = stage_fingerprint(stage, stage_params(stage, inputs), up)
            self._fp_cache[stage] = fp
        return fp

    def run_stage(self, stage: str, ctx: StageContext | None = None) -> StageRecord:
        """Run one stage (or reuse it if its inputs did not change), running stale upstream stages first."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {', '.join(STAGES)}")
        ctx = ctx or StageContext()
        fp = self.fingerprint(stage)
        rec = self.records.get(stage)
        if rec is not None and rec.fingerprint == fp and rec.state in ("done", "reused", "skipped"):
            if rec.state == "skipped":
                return rec
            rec = replace(rec, state="reused", duration_s=0.0, note=rec.note)
            self.records[stage] = rec
            if self.on_record:
                self.on_record(rec, self.outputs.get(stage))
            ctx.progress(1.0, f"{stage}: reused")
            return rec
        for up in UPSTREAM[stage]:
            st = self.state(up)
            if st in ("skipped", "failed", "cancelled", "needs-input"):
                return self._record(stage, "skipped", "", 0.0, note=f"upstream {up} {_state_words(st)}")
            if st not in ("done", "reused"):
                sub = self.run_stage(up, ctx)
                if sub.state not in ("done", "reused"):
                    return self._record(stage, "skipped", "", 0.0, note=f"upstream {up} {_state_words(sub.state)}")
        missing = self.missing_input(stage)
        if missing:
            return self._record(stage, "needs-input", "", 0.0, note=missing)
        started = time.time()
        t0 = time.perf_counter()
        try:
            output, backend, note = getattr(self, f"_stage_{stage}")(ctx)
        except Cancelled as e:
            return self._record(stage, "cancelled", "", time.perf_counter() - t0, error=str(e), started=started)
        except NoRolloutAccepted as e:
            return self._record(stage, "skipped", "", time.perf_counter() - t0, note=str(e), started=started)
        except NeedsInput as e:
            return self._record(stage, "needs-input", "", time.perf_counter() - t0, note=str(e), started=started)
        except Exception as e:  # a stage failure is data for the user, not a crash
            return self._record(stage, "failed", "", time.perf_counter() - t0,
                                error=error_sentence(stage, e), started=started)
        self.outputs[stage] = output
        ctx.progress(1.0, f"{stage}: done")
        return self._record(stage, "done", backend, time.perf_counter() - t0, note=note, started=started)

    def _record(self, stage, state, backend, duration, *, error=None, note="", started=None) -> StageRecord:
        """Store the stage's record (a new version when done) and hand it to `on_record`."""
        if state == "done":
            self._versions[stage] += 1
        rec = StageRecord(
            stage=stage,
            state=state,
            backend=backend,
            params=self.stage_params(stage),
            fingerprint=self.fingerprint(stage),
            duration_s=float(duration),
            version=self._versions[stage],
            error=error,
            note=note,
            started=started if started is not None else time.time(),
        )
        self.records[stage] = rec
        if self.on_record:
            self.on_record(rec, self.outputs.get(stage) if state == "done" else None)
        return rec


def _state_words(state: str) -> str:
    return "needs input" if state == "needs-input" else state
