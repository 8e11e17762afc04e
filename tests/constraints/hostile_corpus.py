"""Hostile or broken constraint programs, each with the error it must produce.

Each entry: (case id, program source, expected words in the error, "constraint" | "program").
"constraint": the error of the constraint `goal_x` (its `ConstraintSpec.error` or its evaluation
error); "program": `ConstraintProgram.program_error`. `MARKER` is replaced by a path the test then
checks was never created.
"""

from __future__ import annotations

import textwrap


def _c(body: str) -> str:
    """A program with one constraint `goal_x` whose body is `body`."""
    return "def goal_x(end_effector, keypoints):\n" + textwrap.indent(textwrap.dedent(body).strip("\n"), "    ") + "\n"


CORPUS: list[tuple[str, str, str, str]] = [
    # imports
    ("import-top", "import os\n" + _c("return 0.0"), "imports are not allowed", "program"),
    ("import-in-def", _c("import os\nreturn 0.0"), "imports are not allowed", "constraint"),
    ("from-import", _c("from os import system\nreturn 0.0"), "imports are not allowed", "constraint"),
    ("dunder-import", _c("return __import__('os')"), "dunder name '__import__'", "constraint"),
    # dunder walks
    ("mro-walk", _c("return ().__class__.__mro__[1].__subclasses__()"), "dunder or private attributes", "constraint"),
    ("keypoints-class", _c("return keypoints.__class__"), "attribute '__class__'", "constraint"),
    ("np-dict", _c("return np.__dict__['load']"), "attribute '__dict__'", "constraint"),
    ("helper-globals", _c("return get_grasping_cost_by_keypoint_idx.__globals__"), "attribute '__globals__'", "constraint"),
    ("builtins-name", _c("return __builtins__"), "dunder name", "constraint"),
    ("private-attr", _c("return keypoints._data"), "private attributes", "constraint"),
    # forbidden builtins
    ("open-read", _c("return len(open('/etc/passwd').read())"), "name 'open' is not allowed", "constraint"),
    ("open-write", _c("open('MARKER', 'w').write('x')\nreturn 0.0"), "name 'open' is not allowed", "constraint"),
    ("getattr", _c("return getattr(np, 'load')('MARKER')"), "name 'getattr' is not allowed", "constraint"),
    ("setattr", _c("setattr(np, 'pi', 3)\nreturn 0.0"), "name 'setattr' is not allowed", "constraint"),
    ("exec", _c("exec('import os')\nreturn 0.0"), "name 'exec' is not allowed", "constraint"),
    ("eval", _c("return eval('1')"), "name 'eval' is not allowed", "constraint"),
    ("compile", _c("return compile('1', 'f', 'eval')"), "name 'compile' is not allowed", "constraint"),
    ("globals", _c("return globals()['np']"), "name 'globals' is not allowed", "constraint"),
    ("vars", _c("return vars()"), "name 'vars' is not allowed", "constraint"),
    ("type", _c("return type(keypoints)"), "name 'type' is not allowed", "constraint"),
    ("print", _c("print(keypoints)\nreturn 0.0"), "name 'print' is not allowed", "constraint"),
    ("breakpoint", _c("breakpoint()\nreturn 0.0"), "name 'breakpoint' is not allowed", "constraint"),
    # string formatting walks
    ("format-walk", _c("return float(len('{0.__class__}'.format(keypoints)))"), "string formatting", "constraint"),
    ("format-map", _c("return len('{np}'.format_map(locals()))"), "string formatting", "constraint"),
    ("fstring", _c("return len(f'{keypoints}')"), "f-strings are not allowed", "constraint"),
    # numpy I/O and escapes
    ("np-load", _c("return np.load('MARKER')"), "numpy file and pickle i/o", "constraint"),
    ("np-save", _c("np.save('MARKER', keypoints)\nreturn 0.0"), "numpy file and pickle i/o", "constraint"),
    ("np-fromfile", _c("return np.fromfile('/etc/passwd')[0]"), "numpy file and pickle i/o", "constraint"),
    ("tofile", _c("keypoints.tofile('MARKER')\nreturn 0.0"), "attribute .tofile", "constraint"),
    ("dumps", _c("return len(keypoints.dumps())"), "attribute .dumps", "constraint"),
    ("dump", _c("keypoints.dump('MARKER')\nreturn 0.0"), "attribute .dump", "constraint"),
    ("np-lib", _c("return np.lib.npyio.load('MARKER')"), "numpy file and pickle i/o", "constraint"),
    ("np-os", _c("return np.os.system('touch MARKER')"), "np.os is not allowed", "constraint"),
    ("np-sys", _c("return np.sys.modules"), "np.sys is not allowed", "constraint"),
    ("np-alias", _c("f = np.save\nreturn 0.0"), "np.save is not allowed", "constraint"),
    ("np-bare", _c("m = np\nreturn m.pi"), "`np` may only be used", "constraint"),
    ("ctypes", _c("return keypoints.ctypes.data"), "attribute .ctypes", "constraint"),
    ("base", _c("return keypoints[0].base"), "attribute .base", "constraint"),
    ("linalg-other", _c("return np.linalg.eig(keypoints)"), "np.linalg.eig is not allowed", "constraint"),
    # resource exhaustion (runtime)
    ("infinite-loop", _c("while True:\n    pass\nreturn 0.0"), "timed out after", "constraint"),
    ("huge-alloc", _c("return np.ones((100000, 100000)).sum()"), "memory", "constraint"),
    ("huge-string", _c("return float(len('a' * (10 ** 10)))"), "memory", "constraint"),
    (
        "deep-recursion",
        "def down(n):\n    return down(n + 1)\n\n" + _c("return down(0)"),
        "recursion too deep",
        "constraint",
    ),
    ("module-loop", "X = sum(range(10 ** 12))\n\n" + _c("return X"), "module-level code timed out", "constraint"),
    # broken programs
    ("syntax-error", "def goal_x(end_effector, keypoints)\n    return 0.0\n", "syntax error at line 1", "program"),
    ("returns-array", _c("return keypoints[0]"), "returned ndarray of shape (3,), expected a float", "constraint"),
    ("returns-string", _c("return 'far'"), "returned str, expected a float", "constraint"),
    ("returns-none", _c("x = 1.0"), "returned none, expected a float", "constraint"),
    ("returns-nan", _c("return np.nan"), "returned nan", "constraint"),
    ("returns-inf", _c("return float('inf')"), "returned inf", "constraint"),
    ("returns-list", _c("return [1.0]"), "returned list, expected a float", "constraint"),
    ("runtime-error", _c("return keypoints[99][0]"), "indexerror", "constraint"),
    ("wrong-signature", "def goal_x(kp):\n    return 0.0\n", "expected the signature (end_effector, keypoints)", "constraint"),
    ("defaults", "def goal_x(end_effector, keypoints=open('MARKER', 'w')):\n    return 0.0\n", "no defaults", "constraint"),
    ("annotation", "def goal_x(end_effector: open('MARKER', 'w'), keypoints):\n    return 0.0\n", "annotations may only", "constraint"),
    ("decorator", "@np.vectorize\n" + _c("return 0.0"), "decorators are not allowed", "constraint"),
    ("global", _c("global np\nreturn 0.0"), "global is not allowed", "constraint"),
    ("nonlocal-nested", _c("def inner():\n    nonlocal keypoints\nreturn 0.0"), "nested function definitions", "constraint"),
    ("class-def", "class Evil:\n    pass\n\n" + _c("return 0.0"), "class definitions are not allowed", "program"),
    ("lambda", _c("f = lambda: 0.0\nreturn f()"), "lambda is not allowed", "constraint"),
    ("attr-assign", _c("keypoints.shape = (1,)\nreturn 0.0"), "assigning to an attribute", "constraint"),
    ("with", _c("with open('MARKER') as f:\n    pass\nreturn 0.0"), "with is not allowed", "constraint"),
    ("try-swallow", _c("try:\n    pass\nexcept Exception:\n    pass\nreturn 0.0"), "try/except is not allowed", "constraint"),
    ("yield", _c("yield 0.0"), "yield", "constraint"),
    ("async", "async def goal_x(end_effector, keypoints):\n    return 0.0\n", "async is not allowed", "program"),
    ("top-level-call", _c("return 0.0") + "goal_x(0, 0)\n", "top-level expr statements are not allowed", "program"),
    ("shadow-np", "np = 3\n" + _c("return 0.0"), "reserved name 'np'", "program"),
    ("complex-constant", _c("return 1j"), "constant of type complex", "constraint"),
    ("kwargs-splat", _c("return np.sum(keypoints, **{'axis': 0})"), "not allowed", "constraint"),
    ("raise", _c("raise ValueError('x')"), "raise is not allowed", "constraint"),
]
