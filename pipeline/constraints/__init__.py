"""Constraint programs: parsing (AST whitelist), the sandbox, Eq. 2 costs and ReKep import/export.

See DESIGN.md section 4. Everything here is a plain function of the dataclasses in
`pipeline.core.types`; untrusted code runs only inside `Sandbox`'s worker process.
"""

from pipeline.constraints.check import CheckReport, CheckRow, check_program
from pipeline.constraints.cost import scope_mask, spatial_cost, spatial_costs, stage_windows
from pipeline.constraints.parse import parse_program
from pipeline.constraints.rekep import export_rekep, import_rekep
from pipeline.constraints.sandbox.host import BatchEvaluator, EvalResult, Rescore, ResidentInputs, Sandbox, SandboxConfig

__all__ = [
    "BatchEvaluator",
    "CheckReport",
    "CheckRow",
    "EvalResult",
    "Rescore",
    "ResidentInputs",
    "Sandbox",
    "SandboxConfig",
    "check_program",
    "export_rekep",
    "import_rekep",
    "parse_program",
    "scope_mask",
    "spatial_cost",
    "spatial_costs",
    "stage_windows",
]
