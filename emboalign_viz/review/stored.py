"""A stored session's stage outputs as review reads them: no Trial, no model, no sandbox.

`StoredTrial` loads the newest done output of every stage that `explain`, `triage` and `diff` read,
or the outputs as they stood at an earlier version of the selection (`at_selection`). It reads only
the stage folders; the simulator's private truth (eval_only/) is never opened here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from emboalign_viz.store.schema import SessionError
from emboalign_viz.store.session import Session
from pipeline.core.types import STAGES
from pipeline.execute.base import is_judged

# What review reads, in stage order.
READ = ("observation", "keypoints", "constraints", "plausibility", "tracking", "depth", "selection", "grasp",
        "retarget", "optimize", "execute")


@dataclass(frozen=True)
class StoredTrial:
    """The outputs of one session (or one selection version of it) by stage; absent stages are missing."""

    session_id: str
    path: Path | None  # None for a trial held in memory that no session stores
    task: str
    seed: int
    config: Any  # PipelineConfig
    outputs: dict[str, Any]
    versions: dict[str, int]  # stage -> the version loaded
    fingerprints: dict[str, str | None]  # stage -> stored input fingerprint of that version
    backends: dict[str, str]  # stage -> backend of that version
    label: str  # "SESSION" or "SESSION@selection=N"
    verdict: Any = None  # the session's newest verdict (any source: sim, controller, robot, human); None: none
    loaded: tuple[str, ...] = STAGES  # the stages that were read (a stage outside it is unknown, not absent)


    def get(self, stage: str) -> Any:
        """The output of `stage`, None when it did not run (or is not stored)."""
        return self.outputs.get(stage)

    def accepted_track(self) -> tuple[Any, int | None]:
        """(the accepted rollout's lifted tracks, its index); (None, None) when nothing was accepted, and
        (None, i) when rollout i was accepted but its tracks are not loaded."""
        sel, lifted = self.get("selection"), self.get("depth")
        acc = sel.selection.accepted if sel is not None else None
        return (lifted.get(acc) if lifted is not None and acc is not None else None), acc


def _parse(spec: str) -> tuple[str, int | None]:
    """"DIR" or "DIR@N" (N: a selection version of that session)."""
    if "@" in spec:
        head, _, v = spec.rpartition("@")
        if head and v.isdigit():
            return head, int(v)
    return spec, None


def load_stored(spec: str | Path, store=None, *, stages: tuple[str, ...] = READ) -> StoredTrial:
    """Load a session by directory, or by id in `store`; "SPEC@N" takes selection version N of it.

    At a selection version N, every stage takes its newest done version that began before selection
    version N + 1 did (so the stages upstream of selection are those N was computed from, and the
    stages downstream are those that followed it).
    """
    path_text, sel_version = _parse(str(spec))
    path = Path(path_text)
    if not (path / "manifest.json").is_file():
        if store is None:
            raise SessionError(str(path / "manifest.json"), "", "no session there (a session directory holds manifest.json)")
        session = store.open(path_text)
    else:
        session = Session.load(path)
    cut = None
    if sel_version is not None:
        done = [r for r in session.records("selection") if r.state == "done"]
        versions = [r.version for r in done]
        if sel_version not in versions:
            raise SessionError(str(session.path / "manifest.json"), "stages.selection",
                               f"no done selection version {sel_version}; expected one of {versions or 'none'}")
        later = [r.started for r in session.records("selection") if r.version > sel_version]
        cut = min(later) if later else None
    outputs, versions_, fps, backends = {}, {}, {}, {}
    for stage in stages:
        if stage not in STAGES:
            raise ValueError(f"stage {stage!r}: expected one of {STAGES}")
        recs = [r for r in session.records(stage) if r.state == "done" and (cut is None or r.started < cut)]
        if not recs:
            continue
        rec = recs[-1]
        outputs[stage] = session.load_output(stage, rec.version)
        versions_[stage], fps[stage], backends[stage] = rec.version, rec.inputs, rec.backend
    config = session.config
    label = session.session_id + (f"@selection={sel_version}" if sel_version is not None else "")
    verdicts = session.verdicts() if sel_version is None else []
    verdict = verdicts[-1] if verdicts else (outputs["execute"].verdict if "execute" in outputs else None)
    return StoredTrial(session_id=session.session_id, path=session.path, task=config.task, seed=config.seed,
                       config=config, outputs=outputs, versions=versions_, fingerprints=fps, backends=backends,
                       label=label, verdict=verdict, loaded=tuple(stages))


def verdict_of(stored: StoredTrial) -> Any:
    """The trial's verdict: the session's newest, else the execute stage's when it judged the task (None
    when it never ran, or only planned: a plan-only or unjudged execution says nothing of the task)."""
    if stored.verdict is not None:
        return stored.verdict
    ex = stored.get("execute")
    return None if ex is None or not is_judged(ex.verdict) else ex.verdict
