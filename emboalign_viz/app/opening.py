"""The store (`AppState`) of the session the app opens: a stored one, or a new demo session.

Neither needs a server: tests and `emboalign-viz bench viewer` build the state here and serve it
themselves, while `emboalign_viz.app.launch` and the session picker serve what these return.
"""

from __future__ import annotations

from pathlib import Path

from emboalign_viz.app.restore import trial_from_session
from emboalign_viz.app.state import AppState
from emboalign_viz.runner import resolve_store
from emboalign_viz.store import Session, SessionStore
from pipeline.core.config import PipelineConfig
from pipeline.graph.trial import Trial


def demo_state(task: str = "stack", seed: int = 0, store: Path | None = None,
               config: PipelineConfig | None = None) -> AppState:
    """A fresh session on the embedded tabletop with the observation loaded, later stages pending."""
    from pipeline.sim import make_world  # heavy: pipeline.sim loads open3d, needed only for the tabletop

    cfg = config or PipelineConfig(task=task, seed=seed)
    cfg.validate()
    store_obj = SessionStore(resolve_store(store))
    store_obj.ensure_writable()
    world = make_world(cfg.task, cfg.seed, cfg.width, cfg.height)
    session = store_obj.create(cfg, world.instruction, task=cfg.task)
    session.save_eval_only("world", world.to_dict())
    trial = Trial(cfg, world=world)
    state = AppState(trial, session, recording="primary")
    state.submit("stage", "observation")
    state.wait_idle(60)
    return state


def open_state(path: Path | str) -> AppState:
    """The store of a stored session: done stages loaded, the rest not run."""
    session = Session.load(Path(path))
    trial = trial_from_session(session)
    mode = "extra" if (session.path / "recording.rrd").exists() else "primary"
    return AppState(trial, session, recording=mode)
