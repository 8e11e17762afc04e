"""Setting a program's module constants in its source (e.g. `grasp_keypoint = 3`), never executing it.

The source is edited on the line the constant is assigned on, so everything else (comments, the
constraints) stays as written; a constant that is not assigned yet is appended at the end.
"""

from __future__ import annotations

import ast

from pipeline.constraints.parse import CONSTANT_NAMES


def with_constant(source: str, name: str, value: int | list[int]) -> str:
    """`source` with the module-level `name = value` (replacing its top-level assignment, else appended).

    Raises:
        ValueError: `name` is not a program constant, or the source does not parse (fix it in the editor
            first).
    """
    if name not in CONSTANT_NAMES:
        raise ValueError(f"{name!r} is not a program constant; expected one of {', '.join(CONSTANT_NAMES)}")
    try:
        tree = ast.parse(source)
    except SyntaxError as e:
        raise ValueError(f"the program does not parse (line {e.lineno}: {e.msg}); fix it before setting {name}")
    line = f"{name} = {value!r}"
    lines = source.splitlines()
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else (
            [node.target] if isinstance(node, ast.AnnAssign) else [])
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            if len(targets) != 1 or node.lineno != node.end_lineno:
                raise ValueError(f"line {node.lineno}: `{name}` is assigned in a way this edit does not rewrite; "
                                 f"set it by hand")
            old = lines[node.lineno - 1]
            indent = old[: len(old) - len(old.lstrip())]
            comment = old[node.end_col_offset:].strip()
            lines[node.lineno - 1] = indent + line + (f"  {comment}" if comment.startswith("#") else "")
            return "\n".join(lines) + ("\n" if source.endswith("\n") else "")
    return source.rstrip("\n") + f"\n\n{line}\n"
