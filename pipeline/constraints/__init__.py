"""Constraint programs: parsing (AST whitelist), the sandbox, Eq. 2 costs, ReKep import/export, the VLM.

Everything here is a plain function of the dataclasses in `pipeline.core.types`; untrusted code runs
only inside `Sandbox`'s worker process. `OpenAIChatVLM` (configured by `OpenAIChatConfig`) is the
stage's real backend: an OpenAI-compatible chat API writes the program (plain HTTP through urllib).
"""

from pipeline.constraints.base import ConstraintWriter, VlmAnswer, write_program
from pipeline.constraints.check import CheckReport, CheckRow, check_program
from pipeline.constraints.cost import scope_mask, spatial_cost, spatial_costs, stage_windows
from pipeline.constraints.embedded import RecordedProgramWriter
from pipeline.constraints.openai import OpenAIChatConfig, OpenAIChatVLM
from pipeline.constraints.parse import parse_program
from pipeline.constraints.rekep import export_rekep, import_rekep
from pipeline.constraints.sandbox.host import BatchEvaluator, Sandbox
from pipeline.constraints.sandbox.records import EvalResult, Rescore, ResidentInputs, SandboxConfig

# The constraints stage's writers by `--vlm` name ("module:Class").
BACKENDS: dict[str, str] = {
    "embedded": "pipeline.constraints.embedded:RecordedProgramWriter",
    "openai": "pipeline.constraints.openai:OpenAIChatVLM",
}

__all__ = [
    "BACKENDS",
    "BatchEvaluator",
    "CheckReport",
    "CheckRow",
    "ConstraintWriter",
    "EvalResult",
    "OpenAIChatConfig",
    "OpenAIChatVLM",
    "RecordedProgramWriter",
    "Rescore",
    "ResidentInputs",
    "Sandbox",
    "SandboxConfig",
    "VlmAnswer",
    "check_program",
    "export_rekep",
    "import_rekep",
    "parse_program",
    "scope_mask",
    "spatial_cost",
    "spatial_costs",
    "stage_windows",
    "write_program",
]
