"""ReKep's on-disk constraint format: `stage{N}_{subgoal|path}_constraints.txt` + `metadata.json`.

Import joins every file into one program (helpers defined in several files are kept once); export
writes each constraint to the file of its stage and scope with every helper (and module constant) it
uses inlined above it. Functions keep their exact source text, so `import(export(p))` gives back the
same constraints, the same code per function and the same metadata.

Note: ReKep's own loader (`utils.exec_safe`) returns every name a file defines as a constraint, so
files with inlined helpers are for this tool and for ReKep forks that load helpers; plain ReKep
programs (no helpers) export to files ReKep loads unchanged.
"""

from __future__ import annotations

import ast
import json
import os
import re
import tempfile
from pathlib import Path

from pipeline.constraints.analysis import analyze
from pipeline.constraints.parse import REKEP_NAME
from pipeline.core.types import ConstraintProgram

FILE_RE = re.compile(r"^stage(\d+)_(subgoal|path)_constraints\.txt$")


def _segments(text: str, path: Path) -> list[tuple[str, str, ast.stmt]]:
    """(kind, name, code) for each top-level statement of one constraints file."""
    try:
        tree = ast.parse(text, filename=str(path))
    except SyntaxError as exc:
        raise ValueError(f"{path}: syntax error at line {exc.lineno}: {exc.msg}; fix the file and import again") from exc
    out = []
    for stmt in tree.body:
        code = ast.get_source_segment(text, stmt)
        if code is None:
            continue
        if isinstance(stmt, ast.FunctionDef):
            out.append(("def", stmt.name, code))
        elif isinstance(stmt, ast.Assign) and len(stmt.targets) == 1 and isinstance(stmt.targets[0], ast.Name):
            out.append(("const", stmt.targets[0].id, code))
        else:
            out.append(("stmt", code, code))
    return out


def import_rekep(folder: str | os.PathLike) -> tuple[str, dict]:
    """Read a ReKep query folder into one program source and its metadata.

    Args:
        folder: A folder with `stage{N}_{subgoal|path}_constraints.txt` files and `metadata.json`.

    Returns:
        (source, metadata). Pass both to `parse_program(source, metadata=metadata, origin="import")`.
    """
    folder = Path(folder)
    meta_path = folder / "metadata.json"
    if not meta_path.is_file():
        raise ValueError(f"{meta_path}: missing; a ReKep folder holds metadata.json next to the stage files")
    try:
        metadata = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{meta_path}: not valid JSON ({exc})") from exc
    if not isinstance(metadata, dict):
        raise ValueError(f"{meta_path}: expected a JSON object")
    files = []
    for p in folder.iterdir():
        m = FILE_RE.match(p.name)
        if m and p.is_file():
            files.append((int(m.group(1)), 0 if m.group(2) == "subgoal" else 1, p))
    if not files:
        raise ValueError(f"{folder}: no stage{{N}}_{{subgoal|path}}_constraints.txt files")
    files.sort()
    helpers: dict[str, tuple[str, Path]] = {}
    order: list[str] = []
    constraints: list[str] = []
    seen_constraints: dict[str, Path] = {}
    by_name: dict[str, str] = {}
    copies: dict[str, tuple[str, Path]] = {}  # constraints inlined into another stage's file
    for stage, kind_i, path in files:
        file_kind = "subgoal" if kind_i == 0 else "path"
        for kind, name, code in _segments(path.read_text(), path):
            m = REKEP_NAME.match(name) if kind == "def" else None
            if m:
                if (int(m.group(1)), m.group(2)) != (stage, file_kind):
                    copies.setdefault(name, (code, path))
                    continue
                if name in seen_constraints:
                    raise ValueError(f"{path}: constraint {name!r} is also defined in {seen_constraints[name]}")
                seen_constraints[name] = path
                constraints.append(code)
                by_name[name] = code
                continue
            if name in helpers:
                if helpers[name][0] != code:
                    raise ValueError(
                        f"{path}: {name!r} differs from its definition in {helpers[name][1]}; "
                        "give one of them another name"
                    )
                continue
            helpers[name] = (code, path)
            order.append(name)
    for name, (code, path) in copies.items():
        if name not in by_name:
            constraints.append(code)
            by_name[name] = code
        elif by_name[name] != code:
            raise ValueError(f"{path}: the copy of {name!r} differs from its definition in {seen_constraints[name]}")
    parts = [helpers[n][0] for n in order] + constraints
    return "\n\n".join(parts) + "\n", metadata


def _uses(mod, name: str, seen: set[str] | None = None) -> set[str]:
    """Module-level names (defs and constants) used by def `name`, transitively."""
    seen = set() if seen is None else seen
    info = mod.functions.get(name)
    if info is None:
        return seen
    module_names = set(mod.functions) | set(mod.constants)
    for node in ast.walk(info.node):
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load) and node.id in module_names:
            if node.id not in seen and node.id != name:
                seen.add(node.id)
                _uses(mod, node.id, seen)
    return seen


def export_rekep(program: ConstraintProgram, metadata: dict, folder: str | os.PathLike) -> None:
    """Write `program` as a ReKep query folder (stage files + metadata.json).

    Constraints whose names are not ReKep's `stage{N}_{subgoal|path}_constraint{M}` are renamed to
    the next free M of their stage and scope; `metadata.json` then records the original names under
    `emboalign_original_names`. Existing `stage*_constraints.txt` files in `folder` are replaced.
    """
    mod = analyze(program.source)
    if mod.tree is None:
        raise ValueError(f"cannot export a program that does not parse: {mod.error}")
    text = program.source
    seg: dict[str, str] = {}
    order: list[str] = []
    for stmt in ast.parse(text).body:
        code = ast.get_source_segment(text, stmt)
        if isinstance(stmt, ast.FunctionDef):
            seg[stmt.name] = code
            order.append(stmt.name)
        elif isinstance(stmt, ast.Assign) and len(stmt.targets) == 1 and isinstance(stmt.targets[0], ast.Name):
            seg[stmt.targets[0].id] = code
            order.append(stmt.targets[0].id)
    files: dict[str, list[str]] = {}
    renamed: dict[str, str] = {}
    used_m: dict[tuple[int, str], set[int]] = {}
    kinds = {}
    for spec in program.constraints:
        kind = "subgoal" if spec.scope == "goal" else "path"
        kinds[spec.name] = (spec.stage, kind)
        m = REKEP_NAME.match(spec.name)
        if m:
            used_m.setdefault((int(m.group(1)), m.group(2)), set()).add(int(m.group(3)))
    for spec in program.constraints:
        if spec.name not in seg:
            continue
        stage, kind = kinds[spec.name]
        fname = f"stage{stage}_{kind}_constraints.txt"
        code = seg[spec.name]
        m = REKEP_NAME.match(spec.name)
        if not (m and int(m.group(1)) == stage and m.group(2) == kind):
            taken = used_m.setdefault((stage, kind), set())
            k = 1
            while k in taken:
                k += 1
            taken.add(k)
            new = f"stage{stage}_{kind}_constraint{k}"
            renamed[new] = spec.name
            code = re.sub(rf"^def\s+{re.escape(spec.name)}\b", f"def {new}", code, count=1)
        files.setdefault(fname, []).append((spec.name, code))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for p in folder.iterdir():
        if FILE_RE.match(p.name) and p.is_file():
            p.unlink()
    for fname, items in files.items():
        deps: set[str] = set()
        for name, _ in items:
            deps |= _uses(mod, name)
        constraint_names = {n for n, _ in items}
        helpers = [seg[n] for n in order if n in deps and n not in constraint_names and n not in kinds]
        # Constraints that other constraints call are inlined like helpers, under their own name.
        helpers += [seg[n] for n in order if n in deps and n in kinds and n not in constraint_names]
        _write_atomic(folder / fname, "\n\n".join(helpers + [code for _, code in items]) + "\n")
    meta = dict(metadata)
    meta.setdefault("num_stages", program.num_stages)
    meta.setdefault("grasp_keypoints", list(program.grasp_keypoints))
    meta.setdefault("release_keypoints", list(program.release_keypoints))
    if renamed:
        meta["emboalign_original_names"] = renamed
    _write_atomic(folder / "metadata.json", json.dumps(meta))


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
