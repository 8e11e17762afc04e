"""The AST whitelist check of a constraint program: which statements, names and attributes it may use.

Nothing here executes code. The names themselves (numpy functions, builtins, value attributes) come
from `sandbox/whitelist.py`, the one list the validator and the sandbox worker's namespaces share.
"""

from __future__ import annotations

import ast

import pipeline.constraints.sandbox.whitelist as W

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
REFUSED = {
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
    REFUSED[ast.TryStar] = "try/except is not allowed"
if hasattr(ast, "Match"):
    REFUSED[ast.Match] = "match is not allowed"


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


def check_identifier(name: str, node: ast.AST, what: str) -> None:
    """Refuse dunder names and names starting with '_' (reserved for the sandbox)."""
    if _is_dunder(name):
        raise ProgramError(f"dunder {what} {name!r} is not allowed", getattr(node, "lineno", None))
    if name.startswith("_") and name != "_":
        raise ProgramError(f"{what} {name!r}: names starting with '_' are reserved", getattr(node, "lineno", None))


def reserved_names() -> frozenset[str]:
    """Names a program may not bind: the builtins it may call, `np` and the grasp helper."""
    return W.SAFE_BUILTINS | {"np", W.GRASP_HELPER}


class FunctionValidator(ast.NodeVisitor):
    """Checks one def body (or a constant's expression) against the whitelist; collects the module defs it calls."""

    def __init__(self, params: tuple[str, ...], module_names: set[str], constants: set[str]):
        self.module_names = module_names
        self.constants = constants
        self.locals: set[str] = set(params)
        self.calls: set[str] = set()  # module-level defs the checked code calls (directly)

    def collect_locals(self, body: list[ast.stmt]) -> None:
        """Every name the body assigns is a local (checked: not reserved, not private)."""
        for stmt in body:
            for node in ast.walk(stmt):
                if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                    check_identifier(node.id, node, "name")
                    if node.id in reserved_names():
                        raise ProgramError(f"cannot assign to the reserved name {node.id!r}", node.lineno)
                    self.locals.add(node.id)

    def generic_visit(self, node: ast.AST) -> None:
        kind = type(node)
        if kind in REFUSED:
            raise ProgramError(REFUSED[kind], getattr(node, "lineno", None))
        if not isinstance(node, _STMT_NODES + _EXPR_NODES):
            raise ProgramError(f"{kind.__name__} is not allowed", getattr(node, "lineno", None))
        super().generic_visit(node)

    def visit_Constant(self, node: ast.Constant) -> None:
        if not isinstance(node.value, (int, float, bool, str, type(None), type(Ellipsis))):
            raise ProgramError(f"constant of type {type(node.value).__name__} is not allowed", node.lineno)

    def visit_Name(self, node: ast.Name) -> None:
        check_identifier(node.id, node, "name")
        if isinstance(node.ctx, ast.Store):
            return
        name = node.id
        if name == "np":  # `np.<allowed>` is handled (and not descended into) by visit_Attribute
            raise ProgramError("`np` may only be used as `np.<function>`", node.lineno)
        if name in self.locals or name in self.module_names or name in self.constants:
            if name in self.module_names:
                self.calls.add(name)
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


def validate_signature(fn: ast.FunctionDef) -> tuple[str, ...]:
    """The parameter names of a module-level def; refuses decorators, defaults, *args and odd annotations."""
    a = fn.args
    if fn.decorator_list:
        raise ProgramError("decorators are not allowed", fn.lineno)
    if a.vararg or a.kwarg or a.kwonlyargs or a.posonlyargs or a.defaults or a.kw_defaults:
        raise ProgramError("only plain positional parameters are allowed (no defaults, *args, **kwargs)", fn.lineno)
    for arg in a.args:
        check_identifier(arg.arg, arg, "parameter")
        if arg.arg in reserved_names():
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
