"""Picking a backend per stage by name: the flags of `run` / `import`, stored in the session.

A choice is a short string per stage (`BackendChoice`), e.g. `--plausibility vjepa2:/models/vjepa2-vitl`
or `--tracker cotracker3:/src/co-tracker`. "embedded" is the offline CPU stand-in of that stage.
Real backends load their weights on first use (`Lazy`), so opening a session or listing its stages
never waits for a model; their names come from the choice, so the stage bar shows which one ran.

| stage | names |
|---|---|
| plausibility | `embedded`, `vjepa2[:CHECKPOINT]` |
| tracking | `embedded`, `cotracker3[:REPO_DIR]` (CC BY-NC 4.0) |
| depth | `embedded`, `depth-anything[:CHECKPOINT]`, `files:DIR`, `command:TEMPLATE` |
| video | `embedded`, `folder:DIR`, `wan[:MODEL_DIR]`, `command:TEMPLATE` |
| vlm | `embedded`, `openai[:MODEL]` (base URL and key from the environment, see pipeline/constraints/openai.py) |
| grasp | `embedded` (the antipodal sampler), `contact-graspnet:MODULE:FUNCTION` (pipeline/grasp/contact_graspnet.py) |

Each stage package's `BACKENDS` says where the class of each name lives ("module:Class"); a real
backend's class reads the rest of its choice in `from_choice(arg, device=..., config=...)`.
"""

from __future__ import annotations

import importlib
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Callable

import numpy as np

from pipeline import constraints, depth, grasp, plausibility, rollouts, tracking
from pipeline.core.config import PipelineConfig
from pipeline.depth import EmbeddedDepth, EmbeddedDepthConfig
from pipeline.grasp import AntipodalConfig, AntipodalGrasp
from pipeline.plausibility import EmbeddedPlausibility, EmbeddedPlausibilityConfig, LatentWorldConfig, LatentWorldModel
from pipeline.tracking import FORMER_TRACKER_NAME, LKConfig, LucasKanadeTracker, RigidSupportTracker, former_tracker

# The backends of each stage with a choice, by name (the flag's value up to the first ":").
STAGE_BACKENDS: dict[str, dict[str, str]] = {
    "plausibility": plausibility.BACKENDS,
    "tracking": tracking.BACKENDS,
    "depth": depth.BACKENDS,
    "video": rollouts.BACKENDS,
    "vlm": constraints.BACKENDS,
    "grasp": grasp.BACKENDS,
}
STAGES_WITH_CHOICE = tuple(STAGE_BACKENDS)
KINDS = {stage: tuple(table) for stage, table in STAGE_BACKENDS.items()}
_FIELD = {"plausibility": "plausibility", "tracking": "tracker", "depth": "depth", "video": "video", "vlm": "vlm",
          "grasp": "grasp"}  # the `Backends` field of each stage


@dataclass(frozen=True)
class BackendChoice:
    """Which backend each stage uses ("embedded" everywhere by default) and on which device."""

    plausibility: str = "embedded"
    tracking: str = "embedded"
    depth: str = "embedded"
    video: str = "embedded"
    vlm: str = "embedded"
    grasp: str = "embedded"
    device: str = "cpu"

    def validate(self) -> "BackendChoice":
        """Raise ValueError naming the flag and the names it takes; returns self."""
        for stage in STAGES_WITH_CHOICE:
            value = getattr(self, stage)
            kind, _, arg = str(value).partition(":")
            if kind not in KINDS[stage]:
                raise ValueError(f"--{stage}: unknown backend {value!r}; expected one of "
                                 + ", ".join(f"{k}[:...]" if k != "embedded" else k for k in KINDS[stage]))
            if kind in ("files", "folder", "command", "contact-graspnet") and not arg:
                raise ValueError(f"--{stage}: {kind} needs a value, e.g. {kind}:PATH")
        return self

    @property
    def is_embedded(self) -> bool:
        """Whether every stage uses its embedded backend."""
        return all(getattr(self, s) == "embedded" for s in STAGES_WITH_CHOICE)

    def to_dict(self) -> dict[str, str]:
        """The choice as stored in the session manifest (`manifest.backends`)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any] | None) -> "BackendChoice":
        """Inverse of `to_dict` (validated); unknown keys are ignored."""
        names = {f.name for f in fields(BackendChoice)}
        return BackendChoice(**{k: str(v) for k, v in (d or {}).items() if k in names}).validate()


@dataclass
class Backends:
    """The backend of every stage with a choice of backend."""

    plausibility: Any
    tracker: Any
    depth: Any
    grasp: Any
    video: Any = None  # pipeline.rollouts.VideoGenerator; None: the embedded tabletop's video model
    vlm: Any = None  # pipeline.constraints.ConstraintWriter; None: the embedded tabletop's recorded program

    @property
    def names(self) -> dict[str, str]:
        """Backend name by stage; "video" and "vlm" only when set (the fingerprints hash this)."""
        out = {
            "plausibility": self.plausibility.name,
            "tracking": self.tracker.name,
            "depth": self.depth.name,
            "grasp": self.grasp.name,
        }
        if self.video is not None:
            out["video"] = self.video.name
        if self.vlm is not None:
            out["vlm"] = self.vlm.name
        return out


def embedded_backends(config: PipelineConfig, rendered_depth: Callable[[int], np.ndarray]) -> Backends:
    """The offline CPU backends; the embedded depth backend reads `rendered_depth(rollout index)`."""
    return Backends(
        plausibility=LatentWorldModel(
            LatentWorldConfig(context=config.plausibility_context, predict=config.plausibility_predict)
        ),
        tracker=RigidSupportTracker(),
        depth=EmbeddedDepth(rendered_depth, EmbeddedDepthConfig(seed=config.seed)),
        grasp=AntipodalGrasp(AntipodalConfig(seed=config.seed)),
    )


class Lazy:
    """A backend built on first use. `name` is known before loading; every other attribute loads it."""

    def __init__(self, name: str, factory: Callable[[], Any]) -> None:
        self.name = name
        self._factory = factory
        self._backend: Any = None

    @property
    def loaded(self) -> bool:
        """Whether the backend has been built."""
        return self._backend is not None

    def get(self) -> Any:
        """The backend, built now if it was not yet."""
        if self._backend is None:
            self._backend = self._factory()
        return self._backend

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("_"):
            raise AttributeError(attr)
        return getattr(self.get(), attr)


def _former_plausibility(config: PipelineConfig) -> Any:
    return EmbeddedPlausibility(EmbeddedPlausibilityConfig(context=config.plausibility_context,
                                                           predict=config.plausibility_predict))


# Embedded backends that were the default before, by the name a session's stage records carry: a
# session made with one keeps it when it is opened again (its stored outputs stay current, and a re-run
# gives what it gave), while a new trial gets today's.
FORMER_EMBEDDED: dict[str, dict[str, Callable[[PipelineConfig], Any]]] = {
    "plausibility": {EmbeddedPlausibility.name: _former_plausibility},
    "tracking": {LucasKanadeTracker.name: lambda config: LucasKanadeTracker(LKConfig()),
                 FORMER_TRACKER_NAME: lambda config: former_tracker()},
}


def restore_former_embedded(trial, recorded: dict[str, str]) -> list[str]:
    """Put back the former embedded backend of each stage whose record names one (`FORMER_EMBEDDED`).

    Args:
        trial: the trial rebuilt from a session (its backends are today's embedded ones).
        recorded: stage -> the backend name of its latest done record.

    Returns:
        The stages whose backend was put back.
    """
    changes: dict[str, Any] = {}
    for stage, former in FORMER_EMBEDDED.items():
        name = recorded.get(stage)
        if name in former and getattr(trial.backends, _FIELD[stage]).name != name:
            changes[_FIELD[stage]] = former[name](trial.config)
    trial.backends = replace(trial.backends, **changes)
    return [s for s in FORMER_EMBEDDED if _FIELD[s] in changes]


def load(spec: str) -> Any:
    """The class a "module:Class" string names; its module is imported now."""
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


def build_backend(stage: str, value: str, device: str, config: PipelineConfig) -> Any:
    """The real backend `value` names for `stage` (e.g. "vjepa2:/models/v"), built now."""
    kind, _, arg = value.partition(":")
    return load(STAGE_BACKENDS[stage][kind]).from_choice(arg, device=device, config=config)


def apply_choice(trial, choice: BackendChoice) -> None:
    """Put the chosen backends into `trial.backends` (the embedded ones stay where "embedded")."""
    choice.validate()
    changes: dict[str, Any] = {}
    for stage in STAGES_WITH_CHOICE:
        value = getattr(choice, stage)
        if value != "embedded":
            changes[_FIELD[stage]] = Lazy(value, _factory(stage, value, choice.device, trial.config))
    trial.backends = replace(trial.backends, **changes)


def _factory(stage: str, value: str, device: str, config: PipelineConfig) -> Callable[[], Any]:
    return lambda: build_backend(stage, value, device, config)
