"""What a constraint program defines: its module-level defs and constants, validated, never executed.

`analyze` parses the source, checks every def and constant against the whitelist (`validate.py`) and
records for each def its parameters, docstring, the defs it calls and whether it may write its
inputs. It also cuts the source into the top-level chunks the sandbox worker compiles and caches one
by one. Never raises for a bad program: problems become `FunctionInfo.error` (the def they belong to)
or `ParsedModule.error`. Results are cached by source text, and each def's check by its own text.
"""

from __future__ import annotations

import ast
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import pipeline.constraints.sandbox.whitelist as W
from pipeline.constraints.validate import (
    REFUSED,
    FunctionValidator,
    ProgramError,
    check_identifier,
    reserved_names,
    validate_signature,
)

MAX_SOURCE_CHARS = 200_000
SIGNATURE = ("end_effector", "keypoints")


@dataclass
class FunctionInfo:
    """One module-level def after validation."""

    name: str
    node: ast.FunctionDef
    lineno: int
    doc: str
    params: tuple[str, ...]
    calls: set[str] = field(default_factory=set)  # module-level defs it calls (directly)
    error: str | None = None
    mutates: bool = False  # item assignment, augmented assignment or an `out=` keyword: may write its inputs
    text: str | None = None  # its exact source lines when they hold this def alone (a cache key), else None

    @property
    def is_constraint_signature(self) -> bool:
        """Whether it takes a constraint's parameters, (end_effector, keypoints)."""
        return self.params == SIGNATURE


def _docstring(fn: ast.FunctionDef) -> str:
    doc = ast.get_docstring(fn) or ""
    for line in doc.splitlines():
        if line.strip():
            return line.strip()
    return ""


def _literal_value(node: ast.expr) -> Any:
    try:
        return ast.literal_eval(node)
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        return None


@dataclass
class ParsedModule:
    """The validated module: defs, constants, and the tree the worker compiles."""

    functions: dict[str, FunctionInfo]
    constants: dict[str, Any]  # literal values of module-level constants (None if not a literal)
    tree: ast.Module | None
    error: str | None
    # The top-level statements the worker runs, as (first line, exact source lines) in order: each
    # chunk re-parses to the same statements (checked once per chunk text), so the worker can compile
    # and cache them one by one with the user's line numbers. None: compile the whole source instead.
    chunks: tuple[tuple[int, str], ...] | None = None


_NEWLINE = re.compile(r"\r\n|\r|\n")  # the tokenizer's (and ast.get_source_segment's) line ends


def _line_starts(source: str) -> list[int]:
    return [0] + [m.end() for m in _NEWLINE.finditer(source)]


def _lines(source: str, starts: list[int], first: int, last: int) -> str:
    """Source lines first..last (1-based, inclusive), line ends included."""
    return source[starts[first - 1] : starts[last] if last < len(starts) else len(source)]


class _BoundedCache:
    """A small thread-safe LRU dict for results that are pure functions of their key."""

    def __init__(self, size: int):
        self.size = size
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            hit = self._d.get(key)
            if hit is not None:
                self._d.move_to_end(key)
            return hit

    def put(self, key, value) -> None:
        with self._lock:
            self._d[key] = value
            while len(self._d) > self.size:
                self._d.popitem(last=False)


# (first line, chunk text) -> whether the text re-parses to the statements it was cut from.
_CHUNK_OK = _BoundedCache(2048)
# (first line, def text, module defs, module constants) -> (calls, error, mutates) of the body check.
_BODY_CACHE = _BoundedCache(2048)


def _chunk_ok(first: int, text: str, stmts: list[ast.stmt]) -> bool:
    key = (first, text)
    ok = _CHUNK_OK.get(key)
    if ok is None:
        try:
            parsed = ast.parse("\n" * (first - 1) + text, filename="<program>", mode="exec").body
            ok = len(parsed) == len(stmts) and all(
                a.lineno == b.lineno and a.end_lineno == b.end_lineno and ast.dump(a) == ast.dump(b)
                for a, b in zip(parsed, stmts)
            )
        except (SyntaxError, ValueError, MemoryError, RecursionError):
            ok = False
        _CHUNK_OK.put(key, ok)
    return ok


def _chunks(source: str, tree: ast.Module) -> tuple[list[tuple[int, str, list[ast.stmt]]], bool]:
    """Top-level statements grouped by shared lines: [(first line, text, statements)], all verified."""
    starts = _line_starts(source)
    groups: list[list] = []
    for stmt in tree.body:
        if groups and stmt.lineno <= groups[-1][1]:
            groups[-1][1] = max(groups[-1][1], stmt.end_lineno)
            groups[-1][2].append(stmt)
        else:
            groups.append([stmt.lineno, stmt.end_lineno, [stmt]])
    out = [(first, _lines(source, starts, first, last), stmts) for first, last, stmts in groups]
    return out, all(_chunk_ok(first, text, stmts) for first, text, stmts in out)


_CACHE: "OrderedDict[str, ParsedModule]" = OrderedDict()
_CACHE_LOCK = threading.Lock()


def analyze(source: str) -> ParsedModule:
    """Validate `source`; never raises. Cached by source text (results are never mutated)."""
    if isinstance(source, str):
        with _CACHE_LOCK:
            hit = _CACHE.get(source)
            if hit is not None:
                _CACHE.move_to_end(source)
                return hit
    mod = _analyze(source)
    if isinstance(source, str):
        with _CACHE_LOCK:
            _CACHE[source] = mod
            while len(_CACHE) > 128:
                _CACHE.popitem(last=False)
    return mod


def _analyze(source: str) -> ParsedModule:
    if not isinstance(source, str):
        return ParsedModule({}, {}, None, f"program source must be a str, got {type(source).__name__}")
    if len(source) > MAX_SOURCE_CHARS:
        return ParsedModule({}, {}, None, f"program is too long ({len(source)} > {MAX_SOURCE_CHARS} characters)")
    try:
        tree = ast.parse(source, filename="<program>", mode="exec")
    except SyntaxError as exc:
        return ParsedModule({}, {}, None, f"syntax error at line {exc.lineno}: {exc.msg}")
    except (ValueError, MemoryError, RecursionError) as exc:
        return ParsedModule({}, {}, None, f"could not parse the program: {type(exc).__name__}: {exc}")
    try:
        return _analyze_tree(tree, source)
    except RecursionError:
        return ParsedModule({}, {}, None, "program is nested too deeply")


def _analyze_tree(tree: ast.Module, source: str) -> ParsedModule:
    groups, verified = _chunks(source, tree)  # before anything below touches the tree
    alone = {id(stmts[0]): text for _, text, stmts in groups if len(stmts) == 1} if verified else {}
    functions: dict[str, FunctionInfo] = {}
    constants: dict[str, Any] = {}
    constant_nodes: list[ast.Assign] = []
    errors: list[str] = []
    kept: list[ast.stmt] = []
    for i, stmt in enumerate(tree.body):
        if isinstance(stmt, ast.FunctionDef):
            if stmt.name in functions:
                errors.append(
                    f"line {stmt.lineno}: function {stmt.name!r} is defined twice "
                    f"(first at line {functions[stmt.name].lineno})"
                )
                continue
            info = FunctionInfo(stmt.name, stmt, stmt.lineno, _docstring(stmt), (), text=alone.get(id(stmt)))
            try:
                check_identifier(stmt.name, stmt, "function name")
                if stmt.name in reserved_names() or stmt.name in W.EXPLAINED_NAMES:
                    raise ProgramError(f"function name {stmt.name!r} is reserved", stmt.lineno)
                info.params = validate_signature(stmt)
            except ProgramError as exc:
                info.error = str(exc)
            functions[stmt.name] = info
            kept.append(stmt)
        elif isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) and isinstance(stmt.value.value, str):
            continue  # a docstring or ReKep's explanatory string
        elif (
            isinstance(stmt, ast.Assign) and len(stmt.targets) == 1 and isinstance(stmt.targets[0], ast.Name)
        ):
            name = stmt.targets[0].id
            try:
                check_identifier(name, stmt, "name")
                if name in reserved_names():
                    raise ProgramError(f"cannot assign to the reserved name {name!r}", stmt.lineno)
            except ProgramError as exc:
                errors.append(str(exc))
                continue
            constants[name] = _literal_value(stmt.value)
            constant_nodes.append(stmt)
            kept.append(stmt)
        else:
            kind = type(stmt)
            what = REFUSED.get(kind) or (
                f"top-level {kind.__name__} statements are not allowed (only defs and `NAME = value`)"
            )
            errors.append(f"line {getattr(stmt, 'lineno', '?')}: {what}")
    module_names = set(functions)
    clash = module_names & set(constants)
    for name in sorted(clash):
        errors.append(f"{name!r} is both a function and a module-level constant")
    const_names = set(constants)
    # Module-level constant expressions: same whitelist, may use earlier constants and numpy only.
    seen: set[str] = set()
    for stmt in constant_nodes:
        v = FunctionValidator((), set(), seen)
        try:
            v.visit(stmt.value)
        except ProgramError as exc:
            errors.append(str(exc))
        seen.add(stmt.targets[0].id)
    names_key = (frozenset(module_names), frozenset(const_names))
    for info in functions.values():
        if info.error:
            continue
        # The body check is a pure function of the def's exact text at its line and of the module's
        # def and constant names: an edit re-checks only the defs it changed.
        body_key = (info.lineno, info.text, names_key) if info.text is not None else None
        hit = _BODY_CACHE.get(body_key) if body_key is not None else None
        if hit is not None:
            calls, info.error, info.mutates = hit
            info.calls = set(calls)
            continue
        v = FunctionValidator(info.params, module_names, const_names)
        try:
            v.collect_locals(info.node.body)
            for stmt in info.node.body:
                v.visit(stmt)
            info.mutates = any(
                isinstance(n, ast.AugAssign)
                or (isinstance(n, ast.Subscript) and isinstance(n.ctx, ast.Store))
                or (isinstance(n, ast.keyword) and n.arg == "out")
                for n in ast.walk(info.node)
            )
        except ProgramError as exc:
            info.error = str(exc)
        info.calls = v.calls
        if body_key is not None:
            _BODY_CACHE.put(body_key, (frozenset(info.calls), info.error, info.mutates))
    chunks = None
    if verified:
        # What the worker runs: the kept statements (defs, constants) minus defs with errors, whose
        # constraints are never evaluated and which nothing valid can reach.
        run = {id(s) for s in kept if not (isinstance(s, ast.FunctionDef) and functions[s.name].error)}
        chunks = tuple((first, text) for first, text, stmts in groups if any(id(s) in run for s in stmts))
    compiled = ast.Module(body=[_strip_annotations(s) for s in kept], type_ignores=[])
    return ParsedModule(functions, constants, compiled, "; ".join(errors) or None, chunks)


def _strip_annotations(stmt: ast.stmt) -> ast.stmt:
    if isinstance(stmt, ast.FunctionDef):
        stmt.returns = None
        for arg in stmt.args.args:
            arg.annotation = None
    return stmt


def transitive_calls(functions: dict[str, FunctionInfo], name: str) -> set[str]:
    """Every module def reachable from `name` (excluding itself unless recursive)."""
    out: set[str] = set()
    todo = list(functions[name].calls)
    while todo:
        n = todo.pop()
        if n in out or n not in functions:
            continue
        out.add(n)
        todo.extend(functions[n].calls)
    return out


def may_mutate(functions: dict[str, FunctionInfo], name: str) -> bool:
    """Whether `name` or anything it calls may write into its arguments."""
    return functions[name].mutates or any(functions[d].mutates for d in transitive_calls(functions, name))
