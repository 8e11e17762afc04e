"""No module of the method reads the simulator's truth or the defect labels (checked with `ast`).

The embedded world keeps its ground truth apart: `pipeline.sim._truth` (true keypoint tracks),
`simulate_truth`, and `SimPrivate` (per rollout: the defect label, poses, visibility) with its
`RolloutTruth` records. Only `pipeline/sim/` itself and the benchmarks (`emboalign_viz/bench/`)
may read them. Everywhere else, in `pipeline/` and in the tool:

- nothing imports `pipeline.sim._truth`, `keypoint_tracks`, `simulate_truth` or `RolloutTruth`,
  and nothing reaches `<module>._truth`;
- the private data (an expression `x.sim_private` / `x.private`, `getattr(x, "sim_private")`, or a
  name bound to one) is only stored (assigned, compared with None, `hasattr`), or saved whole with
  `.to_dict()` to the session's evaluation-only folder (the tool's runner and app state do); no
  attribute of it is read (`.labels`, `.rollouts`, ...), it is not indexed, called or returned;
- one hand-off is allowed, and only where it is: `pipeline/graph/trial.py` passes the embedded
  video model's private data to `rendered_depth(world, private, i)`, so that the embedded depth
  backend gets the rendered depth of a rollout. That is rendered depth, not labels or truth tracks;
  the test checks that this is the only call the private data is passed to.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "emboalign_viz")
MAY_READ = ("pipeline/sim/", "emboalign_viz/bench/")
TRUTH_MODULE = "pipeline.sim._truth"
TRUTH_NAMES = {"keypoint_tracks", "simulate_truth", "RolloutTruth"}
PRIVATE_ATTRS = {"sim_private", "private"}
HANDOFF = ("pipeline/graph/trial.py", "rendered_depth")  # the one call the private data may be given to
STORE_CALLS = {"hasattr"}


def _modules() -> list[tuple[str, str]]:
    out = []
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).as_posix()
            if not rel.startswith(MAY_READ):
                out.append((rel, p.read_text()))
    return out


def _is_private_expr(node: ast.AST, aliases: set[str]) -> bool:
    if isinstance(node, ast.Attribute) and node.attr in PRIVATE_ATTRS:
        return True
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr":
        return len(node.args) >= 2 and isinstance(node.args[1], ast.Constant) and node.args[1].value in PRIVATE_ATTRS
    return isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load) and node.id in aliases


def _call_name(call: ast.Call) -> str:
    f = call.func
    return f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""


def check_source(rel: str, source: str) -> tuple[list[str], list[str]]:
    """(violations, allowed hand-offs) of one module, each as 'path:line: what'."""
    tree = ast.parse(source)
    parent: dict[ast.AST, ast.AST] = {}
    for node in ast.walk(tree):
        for ch in ast.iter_child_nodes(node):
            parent[ch] = node
    bad, handoffs = [], []

    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = {a.name for a in node.names}
            if node.module == TRUTH_MODULE or node.module.startswith(TRUTH_MODULE + ".") or names & TRUTH_NAMES \
                    or (node.module == "pipeline.sim" and "_truth" in names):
                bad.append(f"{rel}:{node.lineno}: imports the truth ({node.module}: {', '.join(sorted(names))})")
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == TRUTH_MODULE or a.name.startswith(TRUTH_MODULE + "."):
                    bad.append(f"{rel}:{node.lineno}: imports {a.name}")
        if isinstance(node, ast.Attribute) and (node.attr == "_truth" or node.attr in TRUTH_NAMES):
            bad.append(f"{rel}:{node.lineno}: reads .{node.attr}")

    aliases: set[str] = set()
    changed = True
    while changed:  # names bound to the private data, e.g. `priv = getattr(trial, "sim_private", None)`
        changed = False
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign) and _is_private_expr(node.value, aliases):
                for t in node.targets:
                    if isinstance(t, ast.Name) and t.id not in aliases:
                        aliases.add(t.id)
                        changed = True

    for node in ast.walk(tree):
        if not _is_private_expr(node, aliases) or isinstance(getattr(node, "ctx", None), ast.Store):
            continue
        up = parent.get(node)
        where = f"{rel}:{node.lineno}"
        if isinstance(up, ast.Attribute):
            grand = parent.get(up)
            if not (up.attr == "to_dict" and isinstance(grand, ast.Call) and grand.func is up):
                bad.append(f"{where}: reads .{up.attr} of the simulator's private data")
        elif isinstance(up, ast.Subscript):
            bad.append(f"{where}: indexes the simulator's private data")
        elif isinstance(up, ast.Call) and up.func is node:
            bad.append(f"{where}: calls the simulator's private data")
        elif isinstance(up, ast.Call):
            name = _call_name(up)
            if (rel, name) == HANDOFF:
                handoffs.append(f"{where}: {name}")
            elif name not in STORE_CALLS:
                bad.append(f"{where}: passes the simulator's private data to {name}()")
        elif isinstance(up, (ast.Compare, ast.Assign, ast.AnnAssign)):
            pass
        elif isinstance(up, ast.IfExp) and isinstance(parent.get(up), ast.Assign) and up.test is not node:
            pass  # `private = video.private if ... else None`: stored
        else:
            bad.append(f"{where}: uses the simulator's private data in a {type(up).__name__}")
    return bad, handoffs


def test_no_module_of_the_method_reads_truth_or_labels():
    mods = _modules()
    assert any(rel == HANDOFF[0] for rel, _ in mods) and len(mods) > 50
    bad, handoffs = [], []
    for rel, src in mods:
        b, h = check_source(rel, src)
        bad += b
        handoffs += h
    assert not bad, "\n".join(bad)
    # the one allowed hand-off is there, and nothing else of its kind
    assert handoffs and all(h.startswith(HANDOFF[0] + ":") and h.endswith(HANDOFF[1]) for h in handoffs), handoffs


def test_the_check_catches_reads():
    """The check is not vacuous: each kind of read is reported."""
    reads = {
        "from pipeline.sim._truth import keypoint_tracks\n": "imports the truth",
        "from pipeline.sim import _truth\n": "imports the truth",
        "import pipeline.sim._truth\n": "imports pipeline.sim._truth",
        "from pipeline.sim._rollouts import simulate_truth\n": "imports the truth",
        "x = sim._truth.keypoint_tracks(w, p, 0, kp)\n": "reads ._truth",
        "labels = trial.sim_private.labels\n": "reads .labels",
        "lab = video.private.rollouts[0].label\n": "reads .rollouts",
        "p = getattr(trial, 'sim_private', None)\nok = p.labels[0] == 'clean'\n": "reads .labels",
        "d = rendered_depth(world, trial.sim_private, 0)\n": "passes the simulator's private data",
        "def f(t):\n    return t.sim_private\n": "in a Return",
    }
    for src, what in reads.items():
        bad, _ = check_source("pipeline/selection/x.py", src)
        assert any(what in b for b in bad), (src, bad)
    stored = ("self.sim_private = video.private if isinstance(video, M) else None\n"
              "if self.sim_private is None:\n    pass\n"
              "session.save_eval_only('sim_private', trial.sim_private.to_dict())\n")
    assert check_source("emboalign_viz/runner.py", stored) == ([], [])
    # the rendered-depth hand-off is allowed in trial.py only
    src = "d = rendered_depth(self.world, self.sim_private, i)\n"
    assert check_source("pipeline/graph/trial.py", src) == ([], ["pipeline/graph/trial.py:1: rendered_depth"])
    assert check_source("pipeline/depth/embedded.py", src)[0]
