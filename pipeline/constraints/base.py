"""The constraints stage (paper Eq. 1a): its backend Protocol and the stage function.

A VLM (a `ConstraintWriter`) writes the constraint program from the annotated keypoint image and the
instruction; `write_program` parses what it wrote into a `ConstraintProgram`. On the embedded tabletop
the recorded programs of `embedded.py` (`RecordedProgramWriter`) stand in for the VLM; the real adapter
is `openai.py` (an OpenAI-compatible chat client). On an imported scene a VLM backend is the only way to
get a program besides writing or importing one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from pipeline.constraints.parse import parse_program
from pipeline.core.context import StageContext
from pipeline.core.types import ConstraintProgram, Keypoints, Observation


@dataclass(frozen=True)
class VlmAnswer:
    """What a VLM wrote: the program source and how it came about (stored with the program)."""

    source: str
    metadata: dict[str, Any] = field(default_factory=dict)  # prompt, raw answer, model, parse errors, ...


class ConstraintWriter(Protocol):
    """Writes a constraint program from the annotated keypoint image and the instruction."""

    name: str

    def write(self, observation: Observation, keypoints: Keypoints, ctx: StageContext) -> VlmAnswer:
        """The program source over `keypoints` (indices as numbered in the image) and how it came about."""
        ...


def write_program(
    writer: ConstraintWriter, observation: Observation, keypoints: Keypoints, ctx: StageContext, *,
    version: int = 1, parent_version: int | None = None,
) -> tuple[ConstraintProgram, dict[str, Any]]:
    """The constraints stage: `writer` writes a program over `keypoints`, which is then parsed.

    Returns:
        (the program, origin "vlm" and backend `writer.name`, with the constraints that failed to
        compile marked; the writer's metadata, as it wrote it).
    """
    answer = writer.write(observation, keypoints, ctx)
    metadata = dict(answer.metadata)
    program = parse_program(answer.source, version=version, parent_version=parent_version, origin="vlm",
                            backend=writer.name, metadata=metadata)
    return program, metadata
