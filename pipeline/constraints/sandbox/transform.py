"""Rewrite a validated scalar function into its batched form (predicated execution of `if`).

The batched function receives `Batched` inputs (see `batched.py`); data operations batch at run
time through that type. What the rewrite adds is control flow: an `if` whose condition differs
between rows runs both branches under masks (`_bx_m`), assignments inside them merge with
`np.where`, and `return` records its value for the rows in the mask (`_bx_ret`, `_bx_done`). An `if`
whose condition is the same for the whole batch runs natively, so recursion with a plain base case
still terminates. `x if c else y`, `and`/`or`/`not` and chained comparisons become calls of the
helpers in `predication.py`, which evaluate both sides only when the condition is batched. The
helpers are named `_bx_<name>` in the rewritten code. Anything with no batched form raises
`Unbatchable` at run time and the caller evaluates that function row by row.
"""

from __future__ import annotations

import ast
import copy
import itertools


class _Subst(ast.NodeTransformer):
    def __init__(self, mapping: dict[str, ast.AST]):
        self.mapping = mapping

    def visit_Name(self, node: ast.Name):
        return self.mapping.get(node.id, node)  # each placeholder occurs once in a template


_TEMPLATES: dict[str, ast.Module] = {}


def _stmts(template: str, **subst: ast.AST) -> list[ast.stmt]:
    tree = _TEMPLATES.get(template)
    if tree is None:
        tree = _TEMPLATES[template] = ast.parse(template)
    tree = copy.deepcopy(tree)
    if not subst:
        return tree.body
    mapping = {f"__{k}__": v for k, v in subst.items()}
    return [_Subst(mapping).visit(s) for s in tree.body]


def _expr(template: str, **subst: ast.AST) -> ast.expr:
    (stmt,) = _stmts(template, **subst)
    assert isinstance(stmt, ast.Expr)
    return stmt.value


def _thunk(node: ast.expr) -> ast.Lambda:
    return ast.Lambda(
        args=ast.arguments(posonlyargs=[], args=[], vararg=None, kwonlyargs=[], kw_defaults=[], kwarg=None, defaults=[]),
        body=node,
    )


class _ExprRewriter(ast.NodeTransformer):
    """IfExp, BoolOp, not and chained comparisons -> calls of the `predication.py` helpers."""

    def visit_IfExp(self, node: ast.IfExp):
        self.generic_visit(node)
        return ast.Call(
            func=ast.Name("_bx_ifexp", ast.Load()), args=[node.test, _thunk(node.body), _thunk(node.orelse)], keywords=[]
        )

    def visit_BoolOp(self, node: ast.BoolOp):
        self.generic_visit(node)
        is_and = ast.Constant(isinstance(node.op, ast.And))
        return ast.Call(
            func=ast.Name("_bx_boolop", ast.Load()), args=[is_and] + [_thunk(v) for v in node.values], keywords=[]
        )

    def visit_UnaryOp(self, node: ast.UnaryOp):
        self.generic_visit(node)
        if isinstance(node.op, ast.Not):
            return ast.Call(func=ast.Name("_bx_notop", ast.Load()), args=[node.operand], keywords=[])
        return node

    def visit_Compare(self, node: ast.Compare):
        self.generic_visit(node)
        if len(node.ops) == 1:
            return node
        parts = []
        left = node.left
        for op, right in zip(node.ops, node.comparators):
            parts.append(ast.Compare(left=copy.deepcopy(left), ops=[op], comparators=[copy.deepcopy(right)]))
            left = right
        return self.visit_BoolOp(ast.BoolOp(op=ast.And(), values=parts))


def _rx(node: ast.expr) -> ast.expr:
    return _ExprRewriter().visit(node)  # the function was deep-copied once in batched_function


def _contains_return(stmts: list[ast.stmt]) -> bool:
    return any(isinstance(n, ast.Return) for s in stmts for n in ast.walk(s))


class _FunctionRewriter:
    def __init__(self):
        self._ids = itertools.count()

    def block(self, stmts: list[ast.stmt], pred: bool, in_pred_loop: bool) -> list[ast.stmt]:
        out: list[ast.stmt] = []
        for stmt in stmts:
            new = self.stmt(stmt, pred, in_pred_loop)
            for n in new:
                ast.copy_location(n, stmt)
            out.extend(new)
            if isinstance(stmt, ast.Return):
                break  # the rest of the block is dead code
        return out or [ast.Pass()]

    def stmt(self, s: ast.stmt, pred: bool, in_pred_loop: bool) -> list[ast.stmt]:
        if isinstance(s, ast.Return):
            value = _rx(s.value) if s.value is not None else ast.Constant(None)
            out = _stmts("_bx_ret, _bx_done = _bx_return(_bx_m, _bx_done, _bx_ret, __V__)", V=value)
            if pred:
                return out + _stmts("_bx_m = _bx_andnot(_bx_m, _bx_done)")
            return out + _stmts("return _bx_ret")
        if isinstance(s, ast.If):
            return self.if_(s, pred, in_pred_loop)
        if isinstance(s, (ast.For, ast.While)):
            return self.loop(s, pred)
        if isinstance(s, (ast.Break, ast.Continue)):
            if in_pred_loop:
                return _stmts("_bx_unbatchable('break/continue under a batched condition')")
            return [s]
        if isinstance(s, ast.Assign):
            return self.assign(s, pred)
        if isinstance(s, ast.AugAssign):
            return self.augassign(s, pred)
        if isinstance(s, ast.Expr):
            if isinstance(s.value, ast.Constant):
                return [s]
            if pred:
                return _stmts("_bx_unbatchable('a call statement under a batched condition')")
            return [ast.Expr(_rx(s.value))]
        if isinstance(s, ast.Assert):
            return [ast.Assert(test=_rx(s.test), msg=s.msg)]
        return [s]  # Pass

    def if_(self, s: ast.If, pred: bool, in_pred_loop: bool) -> list[ast.stmt]:
        k = next(self._ids)
        c, sv = ast.Name(f"_bx_c{k}", ast.Load()), ast.Name(f"_bx_s{k}", ast.Load())
        head = _stmts(f"_bx_c{k} = _bx_truth(__T__)", T=_rx(s.test))
        predicated = _stmts(f"_bx_s{k} = _bx_m") + _stmts("_bx_m = _bx_and(__S__, __C__)", S=sv, C=c)
        predicated.append(
            ast.If(test=_expr("_bx_any(_bx_m)"), body=self.block(s.body, True, True), orelse=[])
        )
        predicated += _stmts("_bx_m = _bx_andnot(_bx_and(__S__, _bx_not(__C__)), _bx_done)", S=sv, C=c)
        if s.orelse:
            predicated.append(ast.If(test=_expr("_bx_any(_bx_m)"), body=self.block(s.orelse, True, True), orelse=[]))
        predicated += _stmts("_bx_m = _bx_andnot(__S__, _bx_done)", S=sv)
        if pred:
            return head + predicated
        if _contains_return(s.body) or _contains_return(s.orelse):
            predicated += _stmts("if _bx_all(_bx_done):\n    return _bx_ret")
        native = ast.If(
            test=_expr("__C__ is True", C=c),
            body=self.block(s.body, False, in_pred_loop),
            orelse=[
                ast.If(
                    test=_expr("__C__ is False", C=c),
                    body=self.block(s.orelse, False, in_pred_loop) if s.orelse else [ast.Pass()],
                    orelse=predicated,
                )
            ],
        )
        return head + [native]

    def loop(self, s: ast.For | ast.While, pred: bool) -> list[ast.stmt]:
        body = self.block(s.body, pred, False)
        orelse = self.block(s.orelse, pred, False) if s.orelse else []
        if isinstance(s, ast.For):
            return [ast.For(target=s.target, iter=_rx(s.iter), body=body, orelse=orelse)]
        test = ast.Call(func=ast.Name("_bx_plain", ast.Load()), args=[_rx(s.test)], keywords=[])
        return [ast.While(test=test, body=body, orelse=orelse)]

    def _assign_one(self, target: ast.expr, value: ast.expr, pred: bool) -> list[ast.stmt]:
        mask = "_bx_m" if pred else "True"
        if isinstance(target, ast.Name):
            if not pred:
                return [ast.Assign(targets=[target], value=value)]
            load = ast.Name(target.id, ast.Load())
            return [ast.Assign(targets=[target], value=_expr("_bx_merge(_bx_m, __V__, __O__)", V=value, O=load))]
        if isinstance(target, ast.Subscript) and isinstance(target.value, ast.Name):
            name = target.value.id
            idx = _rx(target.slice)
            call = _expr(f"_bx_setitem({mask}, {name}, __I__, __V__)", I=idx, V=value)
            return [ast.Assign(targets=[ast.Name(name, ast.Store())], value=call)]
        if isinstance(target, (ast.Tuple, ast.List)) and all(isinstance(e, ast.Name) for e in target.elts):
            if not pred:
                return [ast.Assign(targets=[target], value=value)]
            k = next(self._ids)
            out = _stmts(f"_bx_t{k} = _bx_unpack(__V__, {len(target.elts)})", V=value)
            for i, e in enumerate(target.elts):
                out += self._assign_one(ast.Name(e.id, ast.Store()), _expr(f"_bx_t{k}[{i}]"), True)
            return out
        if pred:
            return _stmts("_bx_unbatchable('this assignment under a batched condition')")
        return [ast.Assign(targets=[target], value=value)]

    def assign(self, s: ast.Assign, pred: bool) -> list[ast.stmt]:
        value = _rx(s.value)
        if len(s.targets) == 1:
            return self._assign_one(s.targets[0], value, pred)
        k = next(self._ids)
        out = [ast.Assign(targets=[ast.Name(f"_bx_a{k}", ast.Store())], value=value)]
        for t in s.targets:
            out += self._assign_one(t, ast.Name(f"_bx_a{k}", ast.Load()), pred)
        return out

    def augassign(self, s: ast.AugAssign, pred: bool) -> list[ast.stmt]:
        op = type(s.op).__name__
        value = _rx(s.value)
        t = s.target
        if isinstance(t, ast.Name):
            load = ast.Name(t.id, ast.Load())
            if pred:
                new = _expr(f"_bx_binop('{op}', __X__, __V__)", X=load, V=value)
                return self._assign_one(ast.Name(t.id, ast.Store()), new, True)
            return [ast.Assign(targets=[ast.Name(t.id, ast.Store())], value=_expr(f"_bx_iop('{op}', __X__, __V__)", X=load, V=value))]
        if not pred:
            return [ast.AugAssign(target=t, op=s.op, value=value)]
        if isinstance(t, ast.Subscript) and isinstance(t.value, ast.Name):
            cur = ast.Subscript(value=ast.Name(t.value.id, ast.Load()), slice=_rx(t.slice), ctx=ast.Load())
            new = _expr(f"_bx_binop('{op}', __X__, __V__)", X=cur, V=value)
            return self._assign_one(t, new, True)
        return _stmts("_bx_unbatchable('this augmented assignment under a batched condition')")


def _local_names(fn: ast.FunctionDef) -> list[str]:
    params = {a.arg for a in fn.args.args}
    names: list[str] = []
    for node in ast.walk(fn):
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            if node.id not in params and node.id not in names:
                names.append(node.id)
    return names


def batched_function(fn: ast.FunctionDef) -> ast.FunctionDef:
    """The batched form of one validated module-level def (same name and parameters)."""
    fn = copy.deepcopy(fn)
    rw = _FunctionRewriter()
    body: list[ast.stmt] = []
    for name in _local_names(fn):
        body += _stmts(f"{name} = _bx_UNDEF")
    body += _stmts("_bx_m = True\n_bx_done = False\n_bx_ret = _bx_UNDEF")
    stmts = fn.body
    if stmts and isinstance(stmts[0], ast.Expr) and isinstance(stmts[0].value, ast.Constant):
        stmts = stmts[1:]
    body += rw.block(stmts, False, False) if stmts else []
    body += _stmts("return _bx_finish(_bx_m, _bx_done, _bx_ret)")
    for n in body:
        if not hasattr(n, "lineno"):
            ast.copy_location(n, fn)
    new = ast.FunctionDef(name=fn.name, args=fn.args, body=body, decorator_list=[], returns=None)
    ast.copy_location(new, fn)
    return ast.fix_missing_locations(new)


_SOURCE_CACHE: dict[object, str] = {}


def batched_parts(functions: list[ast.FunctionDef], keys: list[str | None] | None = None) -> tuple[str, ...]:
    """The batched form of each function as its own source text (each a complete def).

    Each rewrite is cached by `keys[i]` when given (the def's exact source text: the rewrite is a
    pure function of it), else by the function's `ast.dump`.
    """
    parts = []
    for i, fn in enumerate(functions):
        key = keys[i] if keys is not None and keys[i] is not None else None
        key = ("text", key) if key is not None else ("dump", ast.dump(fn))
        text = _SOURCE_CACHE.get(key)
        if text is None:
            text = ast.unparse(batched_function(fn))
            if len(_SOURCE_CACHE) > 2048:
                _SOURCE_CACHE.clear()
            _SOURCE_CACHE[key] = text
        parts.append(text)
    return tuple(parts)


def batched_source(functions: list[ast.FunctionDef], keys: list[str | None] | None = None) -> str:
    """Source text of the batched module (see `batched_parts`)."""
    return "\n\n".join(batched_parts(functions, keys)) + "\n"
