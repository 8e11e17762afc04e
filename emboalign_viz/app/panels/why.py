"""What would change the decision, in the Rollouts tab: the selected rollout's counterfactuals (exact,
from the stored costs: `emboalign_viz.review.explain`) with a "Try" button per counterfactual, and the
optimizer's binding constraints.

"Try" applies the counterfactual through the live-edit path (`ProgramEdit`): an eps, a constraint
switched off (a new program version; the old one stays), or lifting every rollout (`lift_all`). The
gallery's badges (`badge`) come from the same explanation.
"""

from __future__ import annotations

from typing import Callable

import viser

from emboalign_viz.app.program_edits import ProgramEdit
from emboalign_viz.app.state import AppState
from emboalign_viz.review.explain import Action, Explanation, RolloutWhy
from emboalign_viz.review.live import ExplainCache

MAX_ACTIONS = 3


def badge(why: RolloutWhy | None) -> str:
    """A few characters under a gallery thumbnail: what would change this rollout's decision."""
    if why is None:
        return ""
    if why.error:
        return "error"
    if not why.lifted:
        return "not lifted"
    if why.margin is not None:
        return f"margin {why.margin:.2g}"
    if why.blocked_by is not None:
        return f"behind #{why.blocked_by}"
    if why.accept_eps is not None:
        return f"eps>={why.accept_eps:.2g}"
    return ""


def why_markdown(ex: Explanation | None, i: int | None) -> str:
    """The selected rollout's counterfactuals as markdown."""
    if ex is None:
        return "_run selection to see what would change each decision_"
    if i is None:
        return "_select a rollout_"
    try:
        w = ex.rollout(i)
    except KeyError:
        return f"_rollout {i} is not in this selection_"
    lines = [f"**Rollout {i}** · {w.status} · rank {w.rank}"]
    lines += [f"- {s}" for s in w.sentences]
    if ex.notes:
        lines += [f"- _note: {n}_" for n in ex.notes]
    if ex.optimizer is not None and w.status in ("accepted", "fallback"):
        lines.append("")
        lines.append("**Optimizer**")
        lines += [f"- {s}" for s in ex.optimizer.sentences]
    return "\n".join(lines)


def edit_for(action: Action, disabled: tuple[str, ...], client_id: int | None) -> ProgramEdit:
    """The live edit that applies a counterfactual."""
    if action.kind == "eps":
        return ProgramEdit(eps=float(action.eps), client_id=client_id)
    if action.kind == "disable":
        return ProgramEdit(disabled=frozenset(disabled) | {action.constraint}, client_id=client_id)
    if action.kind == "lift":
        return ProgramEdit(lift_all=True, client_id=client_id)
    raise ValueError(f"action kind {action.kind!r}: expected eps, disable or lift")


class WhyPanel:
    """The "What would change it" folder of one browser's Rollouts tab."""

    def __init__(self, gui: viser.GuiApi, state: AppState, client_id: int, notify: Callable[[str], None],
                 cache: ExplainCache) -> None:
        self.state, self.client_id, self._notify = state, client_id, notify
        self.cache = cache
        self._actions: list[Action | None] = [None] * MAX_ACTIONS
        self.folder = gui.add_folder("What would change it", order=22)
        with self.folder:
            self.text = gui.add_markdown("_run selection to see what would change each decision_")
            self.buttons = [gui.add_button("Try", visible=False) for _ in range(MAX_ACTIONS)]
        for j, b in enumerate(self.buttons):
            b.on_click(lambda _e, j=j: self.try_action(j))

    def explanation(self) -> Explanation | None:
        return self.cache.get(self.state.trial)

    def update(self) -> None:
        """Redraw for the selected rollout (after selection ran, or another rollout was picked)."""
        try:
            ex = self.explanation()
        except Exception as e:  # a malformed stored output must not take the page down
            self.text.content = f"_cannot explain this selection: {type(e).__name__}: {e}_"
            ex = None
        i = self.state.selected_rollout(self.client_id)
        if ex is not None and i is not None:
            self.text.content = why_markdown(ex, i)
        elif ex is None:
            self.text.content = why_markdown(None, i)
        acts: list[Action] = []
        if ex is not None and i is not None:
            try:
                acts = list(ex.rollout(i).actions)[:MAX_ACTIONS]
            except KeyError:
                acts = []
        for j, b in enumerate(self.buttons):
            a = acts[j] if j < len(acts) else None
            self._actions[j] = a
            b.visible = a is not None
            if a is not None:
                b.label = f"Try: {a.label}"

    def try_action(self, j: int) -> tuple[bool, str]:
        """Apply counterfactual j of the selected rollout as a live edit."""
        a = self._actions[j] if 0 <= j < len(self._actions) else None
        if a is None:
            return False, "nothing to try"
        ex = self.explanation()
        ok, msg = self.state.submit_program_edit(edit_for(a, ex.disabled if ex else (), self.client_id))
        self._notify(f"{a.label}: {msg}" if ok else msg)
        return ok, msg

    def remove(self) -> None:
        self.folder.remove()
