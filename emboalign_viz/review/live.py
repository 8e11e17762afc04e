"""Review of the trial a process holds in memory (the app's path): its outputs as a `StoredTrial`, and
`explain` of its current selection cached per selection output."""

from __future__ import annotations

from typing import Any

from emboalign_viz.review.explain import Explanation, explain
from emboalign_viz.review.stored import StoredTrial
from pipeline.core.types import STAGES


def stored_from_trial(trial: Any, label: str, session: Any = None) -> StoredTrial:
    """The done outputs of a live `Trial` as a `StoredTrial` (what the session holds of them)."""
    outs = {s: trial.outputs[s] for s in STAGES if trial.state(s) in ("done", "reused") and s in trial.outputs}
    verdict = None
    if session is not None:
        try:
            verdicts = session.verdicts()
            verdict = verdicts[-1] if verdicts else None
        except Exception:  # an unreadable verdict file: judge from the execute output instead
            verdict = None
    return StoredTrial(session_id=label, path=getattr(session, "path", None), task=trial.config.task,
                       seed=trial.config.seed, config=trial.config, outputs=outs,
                       versions={s: r.version for s, r in trial.records.items() if s in outs},
                       fingerprints={s: r.fingerprint for s, r in trial.records.items() if s in outs},
                       backends={s: r.backend for s, r in trial.records.items() if s in outs}, label=label,
                       verdict=verdict)


class ExplainCache:
    """`explain` of a trial's current selection, recomputed only when selection, program or trace change."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._value: Explanation | None = None

    def get(self, trial: Any) -> Explanation | None:
        """The explanation (None before selection has run)."""
        sel = trial.outputs.get("selection") if trial.state("selection") in ("done", "reused") else None
        if sel is None:
            return None
        opt = trial.outputs.get("optimize") if trial.state("optimize") in ("done", "reused") else None
        prog = trial.program
        key = (sel, prog, opt)  # the objects themselves: an id could be reused once one is freed
        if self._key is None or any(a is not b for a, b in zip(key, self._key)):
            self._value = explain(sel, prog, opt.trace if opt is not None else None)
            self._key = key
        return self._value
