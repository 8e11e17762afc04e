"""The machine's suggested failure mode in the Annotate tab: `emboalign_viz.review.triage` over the
session's stage outputs, shown apart from the labels and clearly marked as a suggestion.

It pre-fills the failure-mode field only while this browser's author has no label of their own for the
session; a label the annotator saves is theirs (the suggestion is never stored as a label), and `report`
counts the two apart.
"""

from __future__ import annotations

import viser

from emboalign_viz.app.state import AppState
from emboalign_viz.review.live import stored_from_trial
from emboalign_viz.review.triage import Triage, triage
from emboalign_viz.store.annotations import FAILURE_MODE_LABELS

SHOWN_EVIDENCE = 3


def _md(text: str) -> str:
    return text.replace("*", "\\*").replace("_", "\\_").replace("`", "'")


def suggestion_markdown(tri: Triage | None) -> str:
    """The suggestion with its confidence and strongest evidence."""
    if tri is None:
        return "_machine suggestion: not available_"
    if tri.mode is None:
        return f"🤖 _machine suggestion: none ({_md(tri.summary)})_"
    lines = [f"🤖 **Machine suggestion** (not a label): **{FAILURE_MODE_LABELS.get(tri.mode, tri.mode)}** · "
             f"confidence {tri.confidence:.2f} · {tri.outcome}"]
    for e in [e for e in tri.evidence if e.mode == tri.mode][:SHOWN_EVIDENCE]:
        where = f" · rollout {e.rollout}" if e.rollout is not None else ""
        lines.append(f"- _{e.stage}{where}_: {_md(e.text)}")
    others = [e for e in tri.evidence if e.mode != tri.mode][:1]
    for e in others:
        lines.append(f"- _also ({FAILURE_MODE_LABELS.get(e.mode, e.mode)}, {e.score:.2f})_: {_md(e.text)}")
    return "\n".join(lines)


class SuggestionBox:
    """One browser's view of the machine suggestion (recomputed when the stage outputs change)."""

    def __init__(self, gui: viser.GuiApi, state: AppState) -> None:
        self.state = state
        self._key: tuple | None = None
        self.triage: Triage | None = None
        self.text = gui.add_markdown("")

    def update(self) -> Triage | None:
        """Recompute if the outputs changed, redraw, and return the suggestion."""
        trial = self.state.trial
        key = tuple(trial.outputs.get(s) for s in ("selection", "grasp", "optimize", "execute", "depth")) + (
            len(self.state.session.manifest.get("verdicts", [])) if self.state.session is not None else 0,)
        if self._key is None or any(a is not b for a, b in zip(key[:-1], self._key[:-1])) or key[-1] != self._key[-1]:
            self._key = key
            try:
                sid = self.state.session.session_id if self.state.session is not None else "this trial"
                self.triage = triage(stored_from_trial(trial, sid, self.state.session))
            except Exception as e:  # a suggestion is never worth a crash of the page
                self.triage = None
                self.text.content = f"_machine suggestion failed: {type(e).__name__}: {_md(str(e))}_"
                return None
        self.text.content = suggestion_markdown(self.triage)
        return self.triage
