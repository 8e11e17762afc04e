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
| vlm | `embedded`, `openai[:MODEL]` (base URL and key from the environment, see pipeline/vlm.py) |
| grasp | `embedded` (the antipodal sampler), `contact-graspnet:MODULE:FUNCTION` (pipeline/grasp_external.py) |
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Callable

STAGES_WITH_CHOICE = ("plausibility", "tracking", "depth", "video", "vlm", "grasp")
_FIELD = {"plausibility": "plausibility", "tracking": "tracker", "depth": "depth", "video": "video", "vlm": "vlm"}
KINDS = {
    "plausibility": ("embedded", "vjepa2"),
    "tracking": ("embedded", "cotracker3"),
    "depth": ("embedded", "depth-anything", "files", "command"),
    "video": ("embedded", "folder", "wan", "command"),
    "vlm": ("embedded", "openai"),
    "grasp": ("embedded", "contact-graspnet"),
}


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
        return all(getattr(self, s) == "embedded" for s in STAGES_WITH_CHOICE)

    def to_dict(self) -> dict[str, str]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any] | None) -> "BackendChoice":
        names = {f.name for f in fields(BackendChoice)}
        return BackendChoice(**{k: str(v) for k, v in (d or {}).items() if k in names}).validate()


class Lazy:
    """A backend built on first use. `name` is known before loading; every other attribute loads it."""

    def __init__(self, name: str, factory: Callable[[], Any]) -> None:
        self.name = name
        self._factory = factory
        self._backend: Any = None

    @property
    def loaded(self) -> bool:
        return self._backend is not None

    def get(self) -> Any:
        if self._backend is None:
            self._backend = self._factory()
        return self._backend

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("_"):
            raise AttributeError(attr)
        return getattr(self.get(), attr)


def _plausibility(value: str, device: str, config) -> Lazy:
    def build():
        from pipeline.plausibility.vjepa2 import plausibility_backend

        return plausibility_backend(value, device=device, context=config.plausibility_context,
                                    predict=config.plausibility_predict)
    return Lazy(value, build)


def _tracker(value: str, device: str) -> Lazy:
    _, _, repo = value.partition(":")

    def build():
        from pipeline.tracking.cotracker3 import CoTracker3, CoTrackerConfig

        return CoTracker3(CoTrackerConfig.from_env(repo_dir=repo or None, device=device))
    return Lazy(value, build)


def _depth(value: str, device: str) -> Lazy:
    kind, _, arg = value.partition(":")

    def build():
        if kind == "files":
            from pipeline.depth.files import FileDepth

            return FileDepth(arg)
        from pipeline.depth import depth_anything as da
        if kind == "command":
            return da.ExternalVideoDepth(da.ExternalDepthConfig(command=arg))
        cfg = da.DepthAnythingConfig(device=device, **({"checkpoint": arg} if arg else {}))
        return da.DepthAnythingV2Depth(cfg)
    return Lazy(value, build)


def _video(value: str, device: str) -> Lazy:
    kind, _, arg = value.partition(":")

    def build():
        if kind == "folder":
            from pipeline.rollouts.folder import FolderVideos

            return FolderVideos(arg)
        from pipeline.rollouts import wan as vg
        if kind == "command":
            return vg.ExternalCommandVideos(vg.ExternalVideosConfig(command=arg))
        cfg = vg.WanI2VConfig(device=device, **({"model_id": arg} if arg else {}))
        return vg.WanI2VGenerator(cfg)
    return Lazy(value, build)


def _vlm(value: str) -> Lazy:
    _, _, model = value.partition(":")

    def build():
        from pipeline.constraints.openai import OpenAIChatConfig, OpenAIChatVLM

        return OpenAIChatVLM(OpenAIChatConfig.from_env(model=model or None))
    return Lazy(value, build)


def _grasp(value: str) -> Lazy:
    _, _, entry = value.partition(":")

    def build():
        from pipeline.grasp.contact_graspnet import ContactGraspNetAdapter, ContactGraspNetConfig

        return ContactGraspNetAdapter(ContactGraspNetConfig(entry_point=entry))
    return Lazy(value, build)


def apply_choice(trial, choice: BackendChoice) -> None:
    """Put the chosen backends into `trial.backends` (the embedded ones stay where "embedded")."""
    choice.validate()
    cfg = trial.config
    b = trial.backends
    changes: dict[str, Any] = {}
    if choice.plausibility != "embedded":
        changes["plausibility"] = _plausibility(choice.plausibility, choice.device, cfg)
    if choice.tracking != "embedded":
        changes["tracker"] = _tracker(choice.tracking, choice.device)
    if choice.depth != "embedded":
        changes["depth"] = _depth(choice.depth, choice.device)
    if choice.video != "embedded":
        changes["video"] = _video(choice.video, choice.device)
    if choice.vlm != "embedded":
        changes["vlm"] = _vlm(choice.vlm)
    if choice.grasp != "embedded":
        changes["grasp"] = _grasp(choice.grasp)
    trial.backends = replace(b, **changes)
