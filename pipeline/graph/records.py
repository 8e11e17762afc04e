"""What the stage graph records: the stages' states, what each stage reads, and fingerprints.

A stage's fingerprint hashes its own parameters (`stage_params`) and the fingerprints of the stages
it reads (`UPSTREAM`); it decides whether a stage is reused or stale. Sessions store each record's
fingerprint as its `inputs`, so the hash and the parameters must stay exactly as they are.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from pipeline.core.config import PipelineConfig
from pipeline.execute.embedded import TabletopExecutor

# What each stage reads (its direct upstream stages).
UPSTREAM: dict[str, tuple[str, ...]] = {
    "observation": (),
    "keypoints": ("observation",),
    "constraints": ("keypoints",),
    "rollouts": ("observation",),
    "plausibility": ("rollouts",),
    "tracking": ("rollouts", "keypoints"),
    "depth": ("tracking", "observation"),
    "selection": ("plausibility", "depth", "constraints"),
    "grasp": ("selection", "observation", "constraints"),
    "retarget": ("selection", "grasp"),
    "optimize": ("retarget", "constraints"),
    "execute": ("optimize", "grasp"),
}

# The states a stage can be in, as shown by the CLI and the UI.
STATES = ("not-run", "running", "done", "reused", "stale", "failed", "skipped", "cancelled", "needs-input")


@dataclass(frozen=True)
class StageRecord:
    """What happened when a stage last ran."""

    stage: str
    state: str  # one of STATES
    backend: str
    params: dict[str, Any]
    fingerprint: str
    duration_s: float
    version: int  # how many times this stage has produced an output in this trial
    error: str | None = None
    note: str = ""
    started: float = 0.0  # unix time


@dataclass(frozen=True)
class GraphInputs:
    """Everything the stages' parameters are read from; equal inputs give equal fingerprints."""

    config: PipelineConfig
    backends: tuple[tuple[str, str], ...]  # (role, backend name), sorted: `Backends.names`
    keypoints_version: int | None  # None: no keypoints yet
    program_version: int | None  # None: no constraint program yet
    edited_source: str | None  # the program source the user wrote or imported; None: the VLM's
    imported: bool  # the observation was imported (not the embedded tabletop's)
    has_world: bool  # an embedded tabletop world exists (it executes the trajectory)
    observation_version: int = 1  # > 1: an imported scene's observation was edited (masks set in the app)
    executor: str = ""  # the execute stage's executor when it is not the tabletop's ("plan-only", ...)
    source_edits: tuple[tuple[str, int], ...] = ()  # (stage, n): its videos / depth files were replaced n-1 times


def fingerprint_of(payload: Any) -> str:
    """A short stable hash of a JSON-able payload (keys sorted; other values by `str`)."""
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def stage_fingerprint(stage: str, params: dict[str, Any], upstream: dict[str, Any]) -> str:
    """The fingerprint of `stage` from its parameters and its upstream stages' fingerprints.

    `upstream` maps each stage of `UPSTREAM[stage]` to its fingerprint; the constraints stage adds
    "program_version", the version of its current program.
    """
    return fingerprint_of({"stage": stage, "params": params, "up": upstream})


def stage_params(stage: str, inputs: GraphInputs) -> dict[str, Any]:
    """The parameters of `stage` that its fingerprint hashes (and its record shows)."""
    c = inputs.config
    b = dict(inputs.backends)
    if stage == "observation":
        d = {"task": c.task, "seed": c.seed, "width": c.width, "height": c.height, "imported": inputs.imported}
        if inputs.observation_version > 1:  # only then, so that sessions stored before keep their fingerprints
            d["edit_version"] = inputs.observation_version
        return d
    if stage == "keypoints":
        v = inputs.keypoints_version
        return {"edit_version": v if v is not None and v > 1 else 1}
    if stage == "constraints":
        src = inputs.edited_source
        d = {"source": hashlib.sha1(src.encode()).hexdigest()[:12] if src else "vlm"}
        if "vlm" in b:
            d["backend"] = b["vlm"]
        return d
    edits = dict(inputs.source_edits)
    if stage == "rollouts":
        d = {"n": c.n_rollouts, "t": c.n_frames, "seed": c.seed}
        if "video" in b:
            d["backend"] = b["video"]
        if edits.get(stage, 1) > 1:  # only then, so that sessions stored before keep their fingerprints
            d["source_edit"] = edits[stage]
        return d
    if stage == "plausibility":
        return {"backend": b["plausibility"], "C": c.plausibility_context, "M": c.plausibility_predict}
    if stage in ("tracking", "depth", "grasp"):
        d = {"backend": b[stage]}
        if edits.get(stage, 1) > 1:
            d["source_edit"] = edits[stage]
        return d
    if stage == "selection":
        return {"eps": c.eps, "lift_all": c.lift_all, "fallback": c.fallback,
                "use_diagnostics": c.use_diagnostics, "scope_mode": c.scope_mode,
                "first_frame_max": c.first_frame_max, "camera_motion_max_px": c.camera_motion_max_px}
    if stage == "retarget":
        return {}
    if stage == "optimize":
        # "scene": the keypoints off the grasped object follow the rollout's lifted tracks (before
        # that they were static; a session optimized that way shows this stage as stale)
        return {"optimize": c.optimize.__dict__, "scope_mode": c.scope_mode, "scene": "rollout"}
    if stage == "execute":
        return {"executor": TabletopExecutor.name if inputs.has_world else (inputs.executor or "none")}
    raise KeyError(stage)
