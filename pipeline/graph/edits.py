"""The edits a user makes to a trial, each a new version of its stage: a program, keypoints, an imported
scene's observation (its masks), a fresh keypoint proposal, other rollout videos or depth files.

`SceneEdits` is a part of `pipeline.graph.trial.Trial` (which holds the state these methods read and
write); every edit records its stage as done with a new version, so that what reads it goes stale.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from pipeline.constraints import parse_program
from pipeline.core.context import StageContext
from pipeline.core.types import ConstraintProgram, Keypoints, Observation
from pipeline.keypoints import KeypointConfig, propose_keypoints


def program_failure(program: ConstraintProgram) -> str | None:
    """Why `program` cannot be used at all (None when it can), e.g. "syntax error at line 3: ...".

    A program is unusable when no constraint of it compiled: its source does not parse (the line and
    the parser's message), it defines no constraint, or every constraint has an error. Scoring rollouts
    under it would give every rollout a cost of 0, so selection would "accept" one on no evidence. A
    program where only some constraints failed is usable: those are excluded from costs and marked.
    """
    if any(c.error is None for c in program.constraints):
        return None
    if not program.constraints:
        return program.program_error or "the program defines no constraint `def name(end_effector, keypoints)`"
    first = program.constraints[0]
    why = f"none of its {len(program.constraints)} constraint(s) compiles (first: {first.name}: {first.error})"
    return f"{why}; {program.program_error}" if program.program_error else why


def program_failure_sentence(program: ConstraintProgram) -> str | None:
    """`program_failure` as the constraints stage's error (None when the program can be used)."""
    why = program_failure(program)
    if why is None:
        return None
    return (f"The constraint program (version {program.version}) cannot be used: {why}. Selection, grasp and "
            f"what follows do not run on it; edit the program and store it again.")


class SceneEdits:
    """The edit methods of `Trial` (see there for the attributes they use)."""

    def set_program(self, source: str, *, origin: str = "edit", backend: str = "user",
                    metadata: dict[str, Any] | None = None) -> ConstraintProgram:
        """Store an edited (or imported) constraint program as a new version and make it current.

        A program that cannot be used at all (`program_failure`: it does not compile, or no constraint of
        it does) is kept as the current version, so that it can be shown and edited, but the constraints
        stage is recorded as failed with the reason, and everything that reads it is skipped.
        """
        if metadata is not None:
            self._vlm_meta = dict(metadata)
        parent = self.programs[-1].version if self.programs else None
        prog = parse_program(
            source,
            version=(parent or 0) + 1,
            parent_version=parent,
            origin=origin,
            backend=backend,
            metadata=self._vlm_meta or None,
        )
        self._edited_source = source
        self.programs.append(prog)
        self.outputs["constraints"] = prog
        failure = program_failure_sentence(prog)
        if failure is not None:
            self._record("constraints", "failed", backend, 0.0, error=failure, note=f"version {prog.version} ({origin})")
        else:
            self._record("constraints", "done", backend, 0.0, note=f"version {prog.version} ({origin})")
        return prog

    def set_keypoints(self, keypoints: Keypoints, *, note: str = "edited") -> Keypoints:
        """Store edited keypoints (moved, added, deleted, renumbered) as a new version.

        Everything that reads keypoints (constraints, tracking, ...) becomes stale. The embedded
        VLM writes its program again from the edited keypoints unless the user edited the program.
        """
        old = self.outputs.get("keypoints")
        version = (old.version if old is not None else 0) + 1
        kp = replace(keypoints, version=version)
        self.outputs["keypoints"] = kp
        self._keypoint_versions.append(kp)
        self._record("keypoints", "done", "user", 0.0, note=f"version {version} ({note})")
        return kp

    def set_observation(self, observation: Observation, *, note: str = "edited") -> Observation:
        """An imported scene's observation edited (masks drawn, renamed or deleted): a new version.

        Everything downstream goes stale. The embedded tabletop's observation is rendered from its world
        and cannot be edited.
        """
        if self._imported_observation is None:
            raise ValueError("the embedded tabletop's observation is rendered from its world; only an imported "
                             "scene's observation can be edited")
        if not isinstance(observation, Observation):
            raise TypeError(f"set_observation: expected an Observation, got {type(observation).__name__}")
        self._imported_observation = observation
        self._observation_edit += 1
        self.outputs["observation"] = observation
        self._record("observation", "done", observation.backend, 0.0, note=f"edit {self._observation_edit} ({note})")
        return observation

    def new_source(self, stage: str) -> None:
        """The rollouts' videos or depth files were replaced (a backend of the same name, other files):
        that stage and everything after it go stale, and the session's records say so."""
        if stage not in self._source_edit:
            raise ValueError(f"new_source: expected one of {', '.join(self._source_edit)}, got {stage!r}")
        self._source_edit[stage] += 1

    def propose_keypoints(self, ctx: StageContext | None = None) -> Keypoints:
        """A fresh keypoint proposal from the current observation's masks, stored as a new version
        (it replaces an edited set; use it after the masks changed)."""
        kp = propose_keypoints(self.outputs["observation"], KeypointConfig(), ctx or StageContext())
        return self.set_keypoints(kp, note=f"proposed from the masks, {kp.count} keypoints")
