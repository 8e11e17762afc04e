"""SciPy's private reverse-communication SLSQP core, one small problem at a time; checked at import.

`scipy.optimize.minimize(method="SLSQP")` (SciPy 1.16 and later) drives the compiled core
`scipy.optimize._slsqplib.slsqp`: each call advances the solver until it needs the objective
(state "mode" 1) or its gradient (mode -1) at x, or has finished (any other mode; 0 is success).
The blockwise strategy drives one core per timestep itself, so `Block` hands it the state dict and
the work arrays that SciPy's `_minimize_slsqp` sets up for a bounds-only problem (m = 0). That
layout is private to SciPy and the compiled core does not check the array sizes it is given, so it
is checked once, here at import, against the installed SciPy:

1. the core can be imported and called;
2. the state keys and the work-array shapes that SciPy's own `_minimize_slsqp` sets up (read from
   its source) are the ones `Block` uses;
3. a small bounded quadratic solved through `Block` ends at its known minimum, which also shows
   that the core takes the 11 arguments passed here and keeps the mode protocol above.

`CORE_OK` says whether all three held and `CORE_REASON` what did not; when the core does not
match, `optimize` solves jointly with SciPy's public `minimize` and warns, naming the SciPy version.
"""

from __future__ import annotations

import ast
import inspect
import textwrap

import numpy as np

try:  # private module, compiled core of SLSQP since SciPy 1.16
    from scipy.optimize import _slsqplib
except ImportError:
    _slsqplib = None
try:  # private module: the reference set-up of the core's state and work arrays
    from scipy.optimize import _slsqp_py
except ImportError:
    _slsqp_py = None

_core = getattr(_slsqplib, "slsqp", None)

# The keys of the state dict the core reads and updates in place (a C struct on SciPy's side).
STATE_KEYS: tuple[str, ...] = (
    "acc", "alpha", "f0", "gs", "h1", "h2", "h3", "h4", "t", "t0", "tol",
    "exact", "inconsistent", "reset", "iter", "itermax", "line", "m", "meq", "mode", "n",
)

EXIT_MODES = {
    0: "Optimization terminated successfully",
    2: "More equality constraints than independent variables",
    3: "More than 3*n iterations in LSQ subproblem",
    4: "Inequality constraints incompatible",
    5: "Singular matrix E in LSQ subproblem",
    6: "Singular matrix C in LSQ subproblem",
    7: "Rank-deficient equality constraint subproblem HFTI",
    8: "Positive directional derivative for linesearch",
    9: "Iteration limit reached",
}


def block_shapes(n: int) -> dict[str, tuple[int, ...]]:
    """The work arrays' shapes for n bounded variables and no constraints, as `Block` allocates them."""
    return {
        "indices": (2 * n + 2,),
        "buffer": (n * (n + 1) // 2 + 8 * n * n + 35 * n + 28 + 2 * n * (n + 1),),
        "mult": (2 * n + 2,),
        "C": (1, n),
        "d": (1,),
    }


class Block:
    """The reverse-communication state of one timestep's 6-variable SLSQP problem (bounds only)."""

    N = 6

    def __init__(self, t: int, x0: np.ndarray, ftol: float, maxiter: int) -> None:
        n = self.N
        self.t = t
        self.x = np.clip(np.asarray(x0, dtype=np.float64), 0.0, 1.0).copy()
        acc = float(ftol)
        # The set-up of SciPy's _minimize_slsqp for m = 0 constraints (checked by check_core).
        self.state = dict.fromkeys(STATE_KEYS, 0)
        self.state.update(
            acc=acc, alpha=0.0, f0=0.0, gs=0.0, h1=0.0, h2=0.0, h3=0.0, h4=0.0, t=0.0, t0=0.0,
            tol=10.0 * acc, itermax=int(maxiter), n=n,
        )
        shapes = block_shapes(n)
        self.indices = np.zeros(shapes["indices"], dtype=np.int32)
        self.buffer = np.zeros(shapes["buffer"], dtype=np.float64)
        self.mult = np.zeros(shapes["mult"], dtype=np.float64)
        self.C = np.zeros(shapes["C"], dtype=np.float64, order="F")
        self.d = np.zeros(shapes["d"], dtype=np.float64)
        self.xl, self.xu = np.zeros(n), np.ones(n)
        self.f = self.cost = 0.0
        self.g = np.zeros(n)
        self.per_c: np.ndarray | None = None
        self.eval_x: np.ndarray | None = None
        self.iter_prev = 0
        self.done = False
        # the last accepted iterate: x, its constraint cost and per-constraint costs
        self.acc_x = self.x.copy()
        self.acc_cost = 0.0
        self.acc_per_c: np.ndarray | None = None

    def set_eval(self, f: float, g: np.ndarray, cost: float, per_c: np.ndarray) -> None:
        """Hand over the objective f, its gradient g (6,) and the constraint costs at the current x."""
        self.f, self.g, self.cost, self.per_c = f, g, cost, per_c
        self.eval_x = self.x.copy()

    def advance(self) -> bool:
        """Run SLSQP until it needs an objective at a new point (True) or has finished (False)."""
        while True:
            _core(self.state, self.f, self.g, self.C, self.d, self.x, self.mult, self.xl, self.xu,
                  self.buffer, self.indices)
            np.clip(self.x, 0.0, 1.0, out=self.x)  # SLSQP may overshoot a bound by an ulp
            mode = self.state["mode"]
            if self.state["iter"] > self.iter_prev:
                self.iter_prev = self.state["iter"]
                if self.eval_x is not None and np.array_equal(self.eval_x, self.x):
                    self.acc_x, self.acc_cost, self.acc_per_c = self.x.copy(), self.cost, self.per_c
            if mode == 1:
                return True
            if mode == -1:
                if self.eval_x is not None and np.array_equal(self.eval_x, self.x):
                    continue  # the gradient came with the value: no new evaluation
                return True
            self.done = True
            if self.eval_x is not None and np.array_equal(self.eval_x, self.x):
                self.acc_x, self.acc_cost, self.acc_per_c = self.x.copy(), self.cost, self.per_c
            return False


# --- the check at import -------------------------------------------------------------------------

_ARRAYS = ("indices", "buffer", "mult", "C", "d")
_OPS = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.FloorDiv: lambda a, b: a // b,
    ast.Eq: lambda a, b: a == b,
    ast.NotEq: lambda a, b: a != b,
}


def _value(node: ast.AST, names: dict[str, int]):
    """The integer value of a size expression in SciPy's source; ValueError for anything else."""
    if isinstance(node, ast.Constant) and isinstance(node.value, int):
        return node.value
    if isinstance(node, ast.Name) and node.id in names:
        return names[node.id]
    if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
        return _OPS[type(node.op)](_value(node.left, names), _value(node.right, names))
    if isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in _OPS:
        return _OPS[type(node.ops[0])](_value(node.left, names), _value(node.comparators[0], names))
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "max":
        return max(_value(a, names) for a in node.args)
    if isinstance(node, (ast.List, ast.Tuple)):
        return tuple(_value(e, names) for e in node.elts)
    raise ValueError(f"not a size expression: {ast.unparse(node)}")


def _read_setup(stmts: list[ast.stmt], names: dict[str, int], found: dict) -> None:
    """Collect the state keys and work-array shapes that the statements set up, in source order."""
    for st in stmts:
        if isinstance(st, ast.If):
            try:
                taken = _value(st.test, names)
            except ValueError:
                continue  # a branch on the inputs (bounds, constraints), not on the sizes
            _read_setup(st.body if taken else st.orelse, names, found)
        elif isinstance(st, ast.Assign) and len(st.targets) == 1 and isinstance(st.targets[0], ast.Name):
            name, value = st.targets[0].id, st.value
            if name == "state_dict" and isinstance(value, ast.Dict):
                found["keys"] = frozenset(ast.literal_eval(k) for k in value.keys if k is not None)
            elif name == "buffer_size":
                names[name] = _value(value, names)
            elif name in _ARRAYS and isinstance(value, ast.Call) and getattr(value.func, "attr", "") == "zeros":
                shape = _value(value.args[0], names)
                found[name] = shape if isinstance(shape, tuple) else (shape,)
        elif isinstance(st, ast.AugAssign) and isinstance(st.target, ast.Name) and st.target.id == "buffer_size":
            names["buffer_size"] = _OPS[type(st.op)](names["buffer_size"], _value(st.value, names))


def scipy_setup(n: int) -> tuple[frozenset[str], dict[str, tuple[int, ...]]]:
    """The state keys and work-array shapes that SciPy's `_minimize_slsqp` sets up for n bounded
    variables and no constraints, read from the installed SciPy's source."""
    source = textwrap.dedent(inspect.getsource(_slsqp_py._minimize_slsqp))
    func = ast.parse(source).body[0]
    found: dict = {}
    _read_setup(func.body, {"n": n, "m": 0, "meq": 0, "mieq": 0}, found)
    missing = [k for k in ("keys",) + _ARRAYS if k not in found]
    if missing:
        raise ValueError(f"no set-up of {', '.join(missing)} found")
    return found.pop("keys"), found


def _probe() -> tuple[bool, str]:
    """Solve min ||x - c||^2 over [0, 1]^6 through `Block`; the minimum is clip(c, 0, 1)."""
    c = np.array([-0.5, 0.2, 0.5, 0.8, 1.5, 0.3])
    block = Block(0, np.full(Block.N, 0.5), ftol=1e-12, maxiter=50)
    for _ in range(100):
        d = block.x - c
        block.set_eval(float(d @ d), 2.0 * d, 0.0, np.zeros(0))
        if not block.advance():
            break
    mode, want = block.state["mode"], np.clip(c, 0.0, 1.0)
    if mode != 0 or not np.allclose(block.acc_x, want, atol=1e-6):
        return False, (f"a bounded 6-variable quadratic ended in exit mode {mode} at "
                       f"{np.round(block.acc_x, 4).tolist()} instead of {want.tolist()}")
    return True, ""


def check_core() -> tuple[bool, str]:
    """Check the installed SciPy's private SLSQP core against what `Block` relies on.

    Returns (ok, reason): reason says what did not match ("" when ok).
    """
    if not callable(_core):
        return False, "scipy.optimize._slsqplib.slsqp is missing"
    if _slsqp_py is None:
        return False, "scipy.optimize._slsqp_py is missing"
    try:
        keys, shapes = scipy_setup(Block.N)
    except (AttributeError, OSError, TypeError, ValueError, SyntaxError, KeyError) as e:
        return False, f"could not read the SLSQP set-up in scipy.optimize._slsqp_py ({e})"
    if keys != frozenset(STATE_KEYS):
        missing, extra = sorted(keys - set(STATE_KEYS)), sorted(set(STATE_KEYS) - keys)
        return False, f"state keys differ (SciPy has {missing or 'none'} more, {extra or 'none'} fewer)"
    ours = block_shapes(Block.N)
    differ = [f"{k} {shapes[k]} (ours {ours[k]})" for k in _ARRAYS if shapes[k] != ours[k]]
    if differ:
        return False, f"work-array shapes for n = {Block.N} differ: {', '.join(differ)}"
    try:
        return _probe()
    except Exception as e:  # whatever the private core raises, it does not match
        return False, f"the core failed on a probe problem ({type(e).__name__}: {e})"


CORE_OK, CORE_REASON = check_core()
