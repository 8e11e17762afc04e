"""Build a `ConstraintProgram` from a program's source: its constraints, stages and ReKep metadata.

`parse_program` never executes anything and never raises for a bad program: problems become
`ConstraintSpec.error` (the def they belong to) or `ConstraintProgram.program_error`. The source is
validated by `analysis.analyze`; here the defs become constraints (by signature or by ReKep name),
each with its scope and stage, and the metadata (stages, stage bounds, grasp keypoints) is resolved.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from pipeline.constraints.analysis import analyze, transitive_calls
from pipeline.core.types import ConstraintProgram, ConstraintSpec

REKEP_NAME = re.compile(r"^stage(\d+)_(subgoal|path)_constraint(\d+)$")
STAGE_PREFIX = re.compile(r"^stage(\d+)_")
CONSTANT_NAMES = ("num_stages", "grasp_keypoints", "release_keypoints", "grasp_keypoint", "stage_bounds")


@dataclass(frozen=True)
class ProgramLimits:
    """How big a program may be; one over a cap is refused at once, with the cap named."""

    max_constraints: int = 64
    max_chars: int = 200_000

    def refusal(self, num_chars: int, num_constraints: int | None) -> str | None:
        """Why a program of this size is refused, or None."""
        if num_chars > self.max_chars:
            return (f"the program has {num_chars:,} characters, over the cap of {self.max_chars:,} "
                    "(ProgramLimits.max_chars): refused without parsing")
        if num_constraints is not None and num_constraints > self.max_constraints:
            return (f"the program has {num_constraints:,} constraints, over the cap of {self.max_constraints} "
                    "(ProgramLimits.max_constraints): refused, none evaluated")
        return None


def is_constraint_name(name: str) -> bool:
    """A ReKep `stageN_{subgoal|path}_constraintM` name, or one starting with `goal_` / `path_`."""
    return bool(REKEP_NAME.match(name)) or name.startswith(("goal_", "path_"))


def scope_and_stage(name: str) -> tuple[str, int]:
    """ReKep `stageN_subgoal_constraintM` -> goal of stage N; `..._path_...` -> path; else prefix."""
    m = REKEP_NAME.match(name)
    if m:
        return ("goal" if m.group(2) == "subgoal" else "path"), int(m.group(1))
    sm = STAGE_PREFIX.match(name)
    stage = int(sm.group(1)) if sm else 1
    rest = name[sm.end():] if sm else name
    if rest.startswith("path_") or "_path_" in name:
        return "path", stage
    return "goal", stage


def _int_tuple(value: Any, what: str) -> tuple[int, ...]:
    if value is None:
        return ()
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise ValueError(f"metadata.{what}: expected a list of ints, got {value!r}")
    return tuple(int(v) for v in value)


def parse_program(
    source: str,
    *,
    version: int = 1,
    parent_version: int | None = None,
    origin: str = "vlm",
    backend: str = "embedded:recorded-program",
    metadata: dict | None = None,
    limits: ProgramLimits | None = None,
) -> ConstraintProgram:
    """Parse and validate a constraint program; bad programs carry their errors instead of raising.

    Args:
        source: Python source holding `def name(end_effector, keypoints)` constraints and helpers.
        version: This program version (every edit is a new one).
        parent_version: The version it was edited from.
        origin: "vlm" | "edit" | "import".
        backend: Who wrote it.
        metadata: ReKep metadata keys (num_stages, grasp_keypoints, release_keypoints, grasp_keypoint,
            stage_bounds). Missing keys fall back to module constants of the same name, then defaults.
        limits: The caps on the program's size (default `ProgramLimits()`); a program over one has no
            constraints and a `program_error` that names the cap.
    """
    limits = limits or ProgramLimits()
    text = source if isinstance(source, str) else ""
    refused = limits.refusal(len(text), None)
    if refused:
        return _refused(text, refused, version, parent_version, origin, backend)
    mod = analyze(source)
    meta = dict(metadata or {})
    problems: list[str] = [mod.error] if mod.error else []
    for key in CONSTANT_NAMES:
        if key not in meta and isinstance(mod.constants.get(key), (int, list, tuple)):
            meta[key] = mod.constants[key]
    specs: list[ConstraintSpec] = []
    broken_helpers: dict[str, str] = {}
    for info in mod.functions.values():
        if not info.is_constraint_signature and not is_constraint_name(info.name) and info.error:
            broken_helpers[info.name] = info.error
    used_helpers: set[str] = set()
    for info in mod.functions.values():
        if not (info.is_constraint_signature or is_constraint_name(info.name)):
            continue
        scope, stage = scope_and_stage(info.name)
        error = info.error
        if error is None and not info.is_constraint_signature:
            error = f"line {info.lineno}: expected the signature (end_effector, keypoints), got ({', '.join(info.params)})"
        if error is None:
            deps = transitive_calls(mod.functions, info.name)
            used_helpers |= deps
            bad = sorted(d for d in deps if mod.functions[d].error)
            if bad:
                error = f"uses helper {bad[0]!r}, which has an error: {mod.functions[bad[0]].error}"
        specs.append(ConstraintSpec(info.name, info.doc, scope, stage, True, error, info.lineno))
    refused = limits.refusal(len(text), len(specs))
    if refused:
        return _refused(text, refused, version, parent_version, origin, backend)
    for name, err in broken_helpers.items():
        if name not in used_helpers:
            problems.append(f"helper {name!r}: {err}")
    if mod.tree is not None and not specs and not problems:
        problems.append("the program defines no constraint `def name(end_effector, keypoints)`")
    try:
        num_stages = meta.get("num_stages")
        if num_stages is None:
            num_stages = max([s.stage for s in specs], default=1)
        if not isinstance(num_stages, int) or isinstance(num_stages, bool) or num_stages < 1:
            raise ValueError(f"metadata.num_stages: expected an int >= 1, got {num_stages!r}")
        grasp_keypoints = _int_tuple(meta.get("grasp_keypoints"), "grasp_keypoints")
        release_keypoints = _int_tuple(meta.get("release_keypoints"), "release_keypoints")
        grasp_keypoint = meta.get("grasp_keypoint")
        if grasp_keypoint is None:
            grasp_keypoint = next((g for g in grasp_keypoints if g >= 0), None)
        elif not isinstance(grasp_keypoint, int) or isinstance(grasp_keypoint, bool):
            raise ValueError(f"metadata.grasp_keypoint: expected an int, got {grasp_keypoint!r}")
        bounds = meta.get("stage_bounds")
        if bounds is None:
            bounds = tuple(i / num_stages for i in range(num_stages + 1))
        bounds = tuple(float(b) for b in bounds)
        if len(bounds) != num_stages + 1 or bounds[0] != 0.0 or bounds[-1] != 1.0 or any(
            b1 < b0 for b0, b1 in zip(bounds, bounds[1:])
        ):
            raise ValueError(
                f"metadata.stage_bounds: expected {num_stages + 1} non-decreasing fractions from 0 to 1, got {bounds}"
            )
        for s in specs:
            if s.stage > num_stages:
                problems.append(f"{s.name}: stage {s.stage} exceeds num_stages = {num_stages}")
    except (ValueError, TypeError) as exc:
        problems.append(str(exc))
        num_stages, bounds, grasp_keypoints, release_keypoints, grasp_keypoint = 1, (0.0, 1.0), (), (), None
    return ConstraintProgram(
        source=source if isinstance(source, str) else "",
        constraints=tuple(specs),
        num_stages=num_stages,
        stage_bounds=bounds,
        grasp_keypoint=grasp_keypoint,
        grasp_keypoints=grasp_keypoints,
        release_keypoints=release_keypoints,
        version=version,
        parent_version=parent_version,
        origin=origin,
        backend=backend,
        program_error="; ".join(problems) or None,
    )


def _refused(source: str, why: str, version, parent_version, origin, backend) -> ConstraintProgram:
    return ConstraintProgram(
        source=source, constraints=(), num_stages=1, stage_bounds=(0.0, 1.0), grasp_keypoint=None,
        grasp_keypoints=(), release_keypoints=(), version=version, parent_version=parent_version,
        origin=origin, backend=backend, program_error=why,
    )
