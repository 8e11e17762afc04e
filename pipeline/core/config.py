"""Every tunable of the pipeline, with its default in exactly one place.

`PipelineConfig` is stored in the session manifest and shown in the UI. Edits make a new config
with `dataclasses.replace`; the stage graph compares configs field by field to decide what is stale.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

TASKS: tuple[str, ...] = ("stack", "press", "hammer", "place-securely", "open-lid", "pour")

FALLBACKS: tuple[str, ...] = ("none", "min-cost")
SCOPE_MODES: tuple[str, ...] = ("scoped", "uniform")

# The Nova 2 controller's ServoJ period and TCP speed limit: the robot plan streams at this period under
# this limit (pipeline.robot.plan.PlanConfig), and the embedded tabletop's executor samples a motion the
# same way (pipeline.sim._contact), so both read them from here.
SERVO_PERIOD_S: float = 0.03
TCP_SPEED_MAX_M_S: float = 0.25


@dataclass(frozen=True)
class OptimizeConfig:
    """Eq. 6 as implemented: xi_t = (p_t, r_t), a position in metres and a rotation vector relative to
    xi0_t's orientation, normalised by the workspace box and +-pi; fidelity ||p_t - p0_t||^2 + w_rot ||r_t||^2."""

    lam: float = 0.1  # lambda: weight of the fidelity term
    w_rot: float = 0.1  # weight of the rotation part of the fidelity term, per rad^2
    ftol: float = 1e-9  # SLSQP ftol (the same for ours and the benchmark baseline)
    maxiter: int = 200
    fd_step: float = 1e-6  # finite-difference step in normalised variables
    workspace_min: tuple[float, float, float] = (-0.2, -0.6, -0.05)  # metres, world frame
    workspace_max: tuple[float, float, float] = (0.8, 0.6, 0.8)


@dataclass(frozen=True)
class PipelineConfig:
    """The parameters of one trial."""

    task: str = "stack"
    seed: int = 0
    n_rollouts: int = 16  # N
    n_frames: int = 48  # T
    width: int = 320
    height: int = 240
    eps: float = 1e-2  # selection threshold on the spatial cost (m^2)
    scope_mode: str = "scoped"  # "scoped" (goal/path as written) or "uniform" (Eq. 2 literally)
    lift_all: bool = False  # lift every rollout instead of stopping at the first accepted one
    fallback: str = "none"  # "none" | "min-cost"
    use_diagnostics: bool = False  # reject on first-frame / camera-motion diagnostics too
    first_frame_max: float = 0.08  # mean abs RGB difference (0..1) allowed when diagnostics are used
    camera_motion_max_px: float = 6.0
    plausibility_context: int = 8  # C
    plausibility_predict: int = 4  # M
    optimize: OptimizeConfig = field(default_factory=OptimizeConfig)

    def validate(self) -> None:
        """Raise ValueError naming the field and what was expected."""
        if self.task not in TASKS:
            raise ValueError(f"config.task: unknown task {self.task!r}; expected one of {', '.join(TASKS)}")
        if self.n_rollouts < 1:
            raise ValueError(f"config.n_rollouts: N must be >= 1, got {self.n_rollouts}")
        if self.n_frames < 2:
            raise ValueError(f"config.n_frames: T must be >= 2, got {self.n_frames}")
        if not (self.eps >= 0.0):
            raise ValueError(f"config.eps: eps must be >= 0, got {self.eps}")
        if self.optimize.lam < 0.0:
            raise ValueError(f"config.optimize.lam: lambda must be >= 0, got {self.optimize.lam}")
        if self.fallback not in FALLBACKS:
            raise ValueError(f"config.fallback: expected one of {FALLBACKS}, got {self.fallback!r}")
        if self.scope_mode not in SCOPE_MODES:
            raise ValueError(f"config.scope_mode: expected one of {SCOPE_MODES}, got {self.scope_mode!r}")
        if self.width < 32 or self.height < 32:
            raise ValueError(f"config.width/height: at least 32 px, got {self.width}x{self.height}")

    def to_dict(self) -> dict[str, Any]:
        """The config as plain JSON-able data (what the session manifest stores)."""
        return asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> "PipelineConfig":
        """Inverse of `to_dict`; unknown keys are an error naming the key."""
        known = {f.name for f in fields(PipelineConfig)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"config: unknown field(s) {sorted(unknown)}; expected a subset of {sorted(known)}")
        data = dict(data)
        opt = data.pop("optimize", None)
        cfg = PipelineConfig(**data)
        if opt is not None:
            okn = {f.name for f in fields(OptimizeConfig)}
            bad = set(opt) - okn
            if bad:
                raise ValueError(f"config.optimize: unknown field(s) {sorted(bad)}")
            opt = {k: tuple(v) if isinstance(v, list) else v for k, v in opt.items()}
            cfg = replace(cfg, optimize=OptimizeConfig(**opt))
        return cfg
