"""The repository's layout rules, read from the sources with `ast` (docs/architecture.md, "The import rule").

- one package per stage under pipeline/, in data-flow order;
- pipeline/ never imports viser, rerun or emboalign_viz;
- no import circle among the modules of pipeline/ and emboalign_viz/ (imports inside functions and
  under TYPE_CHECKING count; a package importing its own submodules, or a module its parent, does not);
- no file over 500 lines;
- an import inside a function is of an optional heavy dependency, or says why on its line;
- nothing cites files outside the repository.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "emboalign_viz")
STAGES = ("observation", "keypoints", "constraints", "rollouts", "plausibility", "tracking", "depth", "selection",
          "grasp", "retarget", "optimize", "execute")
HEAVY = {"torch", "transformers", "diffusers", "accelerate", "playwright", "open3d", "rerun", "viser", "pinocchio",
         "tokenizers", "cgn_pytorch", "torch_geometric", "libusb_package"}
MAX_LINES = 500
OUTSIDE = ("DESIGN" + ".md", ".." + "/shared")  # the steering documents, which a clone does not have


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


MODULES = _modules()
TREES = {name: ast.parse(path.read_text(encoding="utf-8")) for name, path in MODULES.items()}


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The dotted names an import statement asks for (relative imports resolved)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        parts = module.split(".")
        if not MODULES[module].name == "__init__.py":
            parts = parts[:-1]
        parts = parts[: len(parts) - (node.level - 1)]
        base = ".".join(parts + ([base] if base else []))
    return [base] + [f"{base}.{a.name}" for a in node.names]


def _project_module(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for module, tree in TREES.items():
        deps = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _targets(module, node):
                    dep = _project_module(target)
                    if dep and dep != module and not dep.startswith(module + ".") and not module.startswith(dep + "."):
                        deps.add(dep)
        graph[module] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("stage", STAGES)
def test_every_stage_has_its_package(stage):
    init = ROOT / "pipeline" / stage / "__init__.py"
    assert init.exists()
    assert ast.get_docstring(ast.parse(init.read_text(encoding="utf-8"))), f"{init}: no docstring"


def test_the_method_never_imports_the_tool_or_the_ui():
    bad = []
    for module, tree in TREES.items():
        if not module.startswith("pipeline"):
            continue
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)) and not getattr(node, "level", 0):
                for target in _targets(module, node):
                    if target.split(".")[0] in ("viser", "rerun", "emboalign_viz"):
                        bad.append(f"{MODULES[module]}:{node.lineno} imports {target}")
    assert bad == []


def test_no_import_circle():
    assert _cycles(_graph()) == []


def test_no_file_over_500_lines():
    long = {str(p.relative_to(ROOT)): n for p in MODULES.values()
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert long == {}


def test_imports_inside_functions_are_heavy_or_say_why():
    bad = []
    for module, tree in TREES.items():
        lines = MODULES[module].read_text(encoding="utf-8").splitlines()
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if not isinstance(node, (ast.Import, ast.ImportFrom)):
                    continue
                roots = {t.split(".")[0] for t in _targets(module, node)}
                if roots <= HEAVY or "#" in lines[node.lineno - 1]:
                    continue
                bad.append(f"{MODULES[module].relative_to(ROOT)}:{node.lineno}: {lines[node.lineno - 1].strip()}")
    assert bad == []


def test_nothing_cites_files_outside_the_repository():
    cited = []
    for path in [*MODULES.values(), *ROOT.glob("docs/*.md"), ROOT / "README.md"]:
        text = path.read_text(encoding="utf-8")
        if any(ref in text for ref in OUTSIDE):
            cited.append(str(path.relative_to(ROOT)))
    assert cited == []
