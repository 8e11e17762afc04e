"""Constraint programs: parsing (AST whitelist), the sandbox, Eq. 2 costs and ReKep import/export.

See DESIGN.md section 4. Everything here is a plain function of the dataclasses in
`pipeline.types`; untrusted code runs only inside `Sandbox`'s worker process.
"""

from ._bench import bench_rescore
from ._check import CheckReport, CheckRow, check_program
from ._cost import scope_mask, spatial_cost, spatial_costs, stage_windows
from ._parse import parse_program
from ._rekep import export_rekep, import_rekep
from ._sandbox import BatchEvaluator, EvalResult, Rescore, ResidentInputs, Sandbox, SandboxConfig

__all__ = [
    "BatchEvaluator",
    "CheckReport",
    "CheckRow",
    "EvalResult",
    "Rescore",
    "ResidentInputs",
    "Sandbox",
    "SandboxConfig",
    "bench_rescore",
    "check_program",
    "export_rekep",
    "import_rekep",
    "parse_program",
    "scope_mask",
    "spatial_cost",
    "spatial_costs",
    "stage_windows",
]
