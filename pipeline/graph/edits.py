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


class SceneEdits:
    """The edit methods of `Trial` (see there for the attributes they use)."""

    def set_program(self, source: str, *, origin: str = "edit", backend: str = "user",
                    metadata: dict[str, Any] | None = None) -> ConstraintProgram:
        """Store an edited (or imported) constraint program as a new version and make it current."""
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
