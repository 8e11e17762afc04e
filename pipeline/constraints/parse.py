"""Parse a constraint program with `ast` and validate it against a whitelist (DESIGN.md section 4).

`parse_program` never executes anything and never raises for a bad program: problems become
`ConstraintSpec.error` (the def they belong to) or `ConstraintProgram.program_error`.
"""

from __future__ import annotations

import ast
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

from pipeline.core.types import ConstraintProgram, ConstraintSpec

from pipeline.constraints.sandbox import whitelist as W

MAX_SOURCE_CHARS = 200_000
SIGNATURE = ("end_effector", "keypoints")
REKEP_NAME = re.compile(r"^stage(\d+)_(subgoal|path)_constraint(\d+)$")
STAGE_PREFIX = re.compile(r"^stage(\d+)_")
CONSTANT_NAMES = ("num_stages", "grasp_keypoints", "release_keypoints", "grasp_keypoint")

_STMT_NODES = (
    ast.Return, ast.Assign, ast.AugAssign, ast.Expr, ast.If, ast.For, ast.While, ast.Break,
    ast.Continue, ast.Pass, ast.Assert,
)
_EXPR_NODES = (
    ast.BoolOp, ast.BinOp, ast.UnaryOp, ast.IfExp, ast.Compare, ast.Call, ast.Constant, ast.Attribute,
    ast.Subscript, ast.Name, ast.List, ast.Tuple, ast.Slice, ast.ListComp, ast.GeneratorExp,
    ast.comprehension, ast.keyword, ast.Load, ast.Store,
    ast.operator, ast.boolop, ast.unaryop, ast.cmpop,
)
_REFUSED = {
    ast.Import: "imports are not allowed",
    ast.ImportFrom: "imports are not allowed",
    ast.Lambda: "lambda is not allowed (write a helper def)",
    ast.ClassDef: "class definitions are not allowed",
    ast.Global: "global is not allowed",
    ast.Nonlocal: "nonlocal is not allowed",
    ast.With: "with is not allowed",
    ast.AsyncWith: "async is not allowed",
    ast.AsyncFunctionDef: "async is not allowed",
    ast.AsyncFor: "async is not allowed",
    ast.Await: "async is not allowed",
    ast.Try: "try/except is not allowed",
    ast.Raise: "raise is not allowed",
    ast.Yield: "yield (generators) is not allowed",
    ast.YieldFrom: "yield (generators) is not allowed",
    ast.Delete: "del is not allowed",
    ast.NamedExpr: "the walrus operator is not allowed",
    ast.JoinedStr: "f-strings are not allowed",
    ast.Dict: "dict literals are not allowed",
    ast.Set: "set literals are not allowed",
    ast.DictComp: "dict comprehensions are not allowed",
    ast.SetComp: "set comprehensions are not allowed",
    ast.Starred: "star-unpacking is not allowed",
    ast.FunctionDef: "nested function definitions are not allowed (define helpers at module level)",
}
if hasattr(ast, "TryStar"):
    _REFUSED[ast.TryStar] = "try/except is not allowed"
if hasattr(ast, "Match"):
    _REFUSED[ast.Match] = "match is not allowed"


class ProgramError(Exception):
    """A whitelist violation at a line of the program."""

    def __init__(self, message: str, lineno: int | None):
        super().__init__(message)
        self.message = message
        self.lineno = lineno

    def __str__(self) -> str:
        return f"line {self.lineno}: {self.message}" if self.lineno else self.message


def _is_dunder(name: str) -> bool:
    return name.startswith("__") or name.endswith("__")


def _check_identifier(name: str, node: ast.AST, what: str) -> None:
    if _is_dunder(name):
        raise ProgramError(f"dunder {what} {name!r} is not allowed", getattr(node, "lineno", None))
    if name.startswith("_") and name != "_":
        raise ProgramError(f"{what} {name!r}: names starting with '_' are reserved", getattr(node, "lineno", None))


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
        return self.params == SIGNATURE


def _reserved() -> frozenset[str]:
    return W.SAFE_BUILTINS | {"np", W.GRASP_HELPER}


class _FunctionValidator(ast.NodeVisitor):
    """Checks one def body against the whitelist; collects the module defs it calls."""

    def __init__(self, info: FunctionInfo, module_names: set[str], constants: set[str]):
        self.info = info
        self.module_names = module_names
        self.constants = constants
        self.locals: set[str] = set(info.params)

    def collect_locals(self, body: list[ast.stmt]) -> None:
        for stmt in body:
            for node in ast.walk(stmt):
                if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                    _check_identifier(node.id, node, "name")
                    if node.id in _reserved():
                        raise ProgramError(f"cannot assign to the reserved name {node.id!r}", node.lineno)
                    self.locals.add(node.id)

    def generic_visit(self, node: ast.AST) -> None:
        kind = type(node)
        if kind in _REFUSED:
            raise ProgramError(_REFUSED[kind], getattr(node, "lineno", None))
        if not isinstance(node, _STMT_NODES + _EXPR_NODES):
            raise ProgramError(f"{kind.__name__} is not allowed", getattr(node, "lineno", None))
        super().generic_visit(node)

    def visit_Constant(self, node: ast.Constant) -> None:
        if not isinstance(node.value, (int, float, bool, str, type(None), type(Ellipsis))):
            raise ProgramError(f"constant of type {type(node.value).__name__} is not allowed", node.lineno)

    def visit_Name(self, node: ast.Name) -> None:
        _check_identifier(node.id, node, "name")
        if isinstance(node.ctx, ast.Store):
            return
        name = node.id
        if name == "np":  # `np.<allowed>` is handled (and not descended into) by visit_Attribute
            raise ProgramError("`np` may only be used as `np.<function>`", node.lineno)
        if name in self.locals or name in self.module_names or name in self.constants:
            if name in self.module_names:
                self.info.calls.add(name)
            return
        if name in W.SAFE_BUILTINS or name == W.GRASP_HELPER:
            return
        reason = W.EXPLAINED_NAMES.get(name, "it is not defined in the program and not in the whitelist")
        raise ProgramError(f"name {name!r} is not allowed: {reason}", node.lineno)

    def visit_Attribute(self, node: ast.Attribute) -> None:
        attr = node.attr
        if _is_dunder(attr) or attr.startswith("_"):
            raise ProgramError(f"attribute {attr!r} is not allowed (no dunder or private attributes)", node.lineno)
        if not isinstance(node.ctx, ast.Load):
            raise ProgramError("assigning to an attribute is not allowed", node.lineno)
        value = node.value
        is_np = isinstance(value, ast.Name) and value.id == "np"
        is_linalg = (
            isinstance(value, ast.Attribute) and value.attr == "linalg"
            and isinstance(value.value, ast.Name) and value.value.id == "np"
        )
        if not (is_np or is_linalg):
            self.visit(value)  # report the innermost problem first (`open(...)` before `.read`)
        if is_np:
            if attr == "linalg":  # `np.linalg.<allowed>` returns before reaching here
                raise ProgramError("`np.linalg` may only be used as `np.linalg.<function>`", node.lineno)
            if attr in W.NUMPY_FUNCTIONS or attr in W.NUMPY_CONSTANTS:
                return
            reason = W.EXPLAINED_NUMPY.get(attr, "only whitelisted numpy math is")
            raise ProgramError(f"np.{attr} is not allowed: {reason}", node.lineno)
        if is_linalg:
            if attr in W.NUMPY_LINALG:
                return
            raise ProgramError(f"np.linalg.{attr} is not allowed: only {sorted(W.NUMPY_LINALG)} are", node.lineno)
        if attr not in W.VALUE_ATTRIBUTES:
            hint = " (string formatting is not allowed)" if attr in ("format", "format_map") else ""
            raise ProgramError(f"attribute .{attr} is not allowed{hint}", node.lineno)

    def visit_Call(self, node: ast.Call) -> None:
        for kw in node.keywords:
            if kw.arg is None:
                raise ProgramError("**kwargs unpacking is not allowed", node.lineno)
        self.generic_visit(node)


def _validate_signature(fn: ast.FunctionDef) -> tuple[str, ...]:
    a = fn.args
    if fn.decorator_list:
        raise ProgramError("decorators are not allowed", fn.lineno)
    if a.vararg or a.kwarg or a.kwonlyargs or a.posonlyargs or a.defaults or a.kw_defaults:
        raise ProgramError("only plain positional parameters are allowed (no defaults, *args, **kwargs)", fn.lineno)
    for arg in a.args:
        _check_identifier(arg.arg, arg, "parameter")
        if arg.arg in _reserved():
            raise ProgramError(f"parameter name {arg.arg!r} is reserved", fn.lineno)
    for ann in [arg.annotation for arg in a.args] + [fn.returns]:
        if ann is None:
            continue
        ok = (isinstance(ann, ast.Name) and ann.id in ("float", "int", "bool")) or (
            isinstance(ann, ast.Attribute) and isinstance(ann.value, ast.Name) and ann.value.id == "np"
            and ann.attr in ("ndarray", "float64")
        ) or (isinstance(ann, ast.Constant) and isinstance(ann.value, str))
        if not ok:
            raise ProgramError("annotations may only be float, int, bool or np.ndarray", fn.lineno)
    return tuple(arg.arg for arg in a.args)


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
                _check_identifier(stmt.name, stmt, "function name")
                if stmt.name in _reserved() or stmt.name in W.EXPLAINED_NAMES:
                    raise ProgramError(f"function name {stmt.name!r} is reserved", stmt.lineno)
                info.params = _validate_signature(stmt)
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
                _check_identifier(name, stmt, "name")
                if name in _reserved():
                    raise ProgramError(f"cannot assign to the reserved name {name!r}", stmt.lineno)
            except ProgramError as exc:
                errors.append(str(exc))
                continue
            constants[name] = _literal_value(stmt.value)
            constant_nodes.append(stmt)
            kept.append(stmt)
        else:
            kind = type(stmt)
            what = _REFUSED.get(kind) or (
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
        dummy = FunctionInfo("<module>", ast.FunctionDef(), stmt.lineno, "", ())
        v = _FunctionValidator(dummy, set(), seen)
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
        v = _FunctionValidator(info, module_names, const_names)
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


def is_constraint_name(name: str) -> bool:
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
    """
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
