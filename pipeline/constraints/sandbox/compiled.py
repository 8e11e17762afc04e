"""A program as the sandbox sends it to the worker: validated again, in its scalar and batched forms.

Host side. `compile_program` never trusts a `ConstraintProgram`'s own fields: it parses the source
again, keeps the constraints that can run, and rewrites their functions into the batched form
(`transform.py`); the worker compiles what it is sent, nothing else.
"""

from __future__ import annotations

import ast
import hashlib
from dataclasses import dataclass

from pipeline.constraints.analysis import analyze, may_mutate
from pipeline.constraints.parse import ProgramLimits, parse_program
from pipeline.constraints.sandbox.transform import batched_parts


def source_key(source: str) -> str:
    """The cache key of a program: the SHA-256 of its source text."""
    return hashlib.sha256(source.encode("utf-8", "surrogatepass")).hexdigest()


@dataclass
class CompiledProgram:
    """What the worker is sent for one program version (keyed by `source_key`)."""

    key: str
    names: tuple[str, ...]  # constraints that can run
    errors: dict[str, str]  # constraints that cannot, with why
    program_error: str | None
    # The program text itself, or its top-level statements as (first line, text) chunks that the worker
    # compiles (and caches) one by one; line numbers in messages are the user's either way.
    scalar_source: str | tuple[tuple[int, str], ...]
    batched_source: str | tuple[str, ...]  # the rewritten functions (see transform.py), whole or one def each
    mutating: tuple[str, ...] = ()  # constraints that may write their inputs: they get copies


def compile_program(source: str, limits: ProgramLimits | None = None) -> CompiledProgram:
    """Validate (again: never trust a ConstraintProgram's own fields) and build both forms."""
    key = source_key(source)
    program = parse_program(source, limits=limits)
    mod = analyze(source)
    errors = {c.name: f"{c.name}: {c.error}" for c in program.constraints if c.error}
    names = tuple(c.name for c in program.constraints if not c.error)
    if program.program_error or mod.tree is None:
        return CompiledProgram(key, (), errors, program.program_error, "", "")
    mutating = tuple(n for n in names if may_mutate(mod.functions, n))
    funcs = [s for s in mod.tree.body if isinstance(s, ast.FunctionDef) and not mod.functions[s.name].error]
    try:
        batched = batched_parts(funcs, [mod.functions[f.name].text for f in funcs])
    except Exception:  # noqa: BLE001 - no batched form: the worker loops
        batched = ()
    scalar = mod.chunks if mod.chunks is not None else source
    return CompiledProgram(key, names, errors, None, scalar, batched, mutating)


def unchecked_program(source: str, limits: ProgramLimits | None = None) -> CompiledProgram:
    """TEST ONLY (`SandboxConfig.test_only_skip_ast_check`): the source as written, no whitelist.

    For the tests that prove the OS layers on their own; the program caps still apply. Every def with
    the constraint signature runs, in its scalar form, on copies of its inputs.
    """
    key = source_key(source)
    program = parse_program(source, limits=limits)
    if program.program_error and not program.constraints:
        return CompiledProgram(key, (), {}, program.program_error, "", "")
    names = program.names
    return CompiledProgram(key, names, {}, None, source, (), names)
