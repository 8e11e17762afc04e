"""`bench review`: how fast the review answers, on a stored trial of N = 16, T = 48 (every rollout lifted).

- `explain` in-process (the app's path): the median of repeated calls, fresh each time (no cache).
- The gallery's counterfactual badges after selection: explain + a badge per rollout + the gallery image.
- `triage` of a store of 100 sessions (one trial copied 100 times): every session loaded from disk and
  triaged, with no shortcut for a successful one (`emboalign-viz triage STORE` skips loading those).

Each figure is printed with its target; the baseline measured in the same run is the gallery image
drawn without badges (what selection already paid before this issue), so the badges' own cost shows.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from emboalign_viz.review import explain, load_stored
from emboalign_viz.review.triage import TRIAGE_STAGES, triage
from emboalign_viz.runner import run_headless
from pipeline.core.config import PipelineConfig

TARGETS = {"explain_ms": 100.0, "badges_ms": 50.0, "triage_100_s": 10.0}


def _median_ms(fn, n: int) -> float:
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1000)
    return float(np.median(ts))


def bench_review(n_rollouts: int = 16, n_frames: int = 48, copies: int = 100) -> dict[str, Any]:
    """Run the benchmark; figures in milliseconds / seconds with their targets."""
    from emboalign_viz.app.panels.rollouts import RolloutRow, gallery_image  # heavy: the app's panels load viser
    from emboalign_viz.app.panels.why import badge  # heavy: viser, as above

    root = Path(tempfile.mkdtemp(prefix="bench-review-"))
    try:
        cfg = replace(PipelineConfig(task="stack", seed=0, n_rollouts=n_rollouts, n_frames=n_frames),
                      lift_all=True)  # every rollout lifted
        prog = root / "never.py"  # a constraint no rollout meets: nothing is accepted, the triage runs in full
        prog.write_text('def never(end_effector, keypoints):\n    """Never satisfied."""\n    return 1.0\n')
        out = run_headless(cfg, store=root / "one", rerun=False, program=prog)
        st = load_stored(out["session"], stages=("rollouts", "constraints", "selection"))
        sel, prog = st.get("selection"), st.get("constraints")
        explain_ms = _median_ms(lambda: explain(sel, prog), 20)
        rs_frames = [r.frames for r in st.get("rollouts").rollouts]  # the frames the gallery draws
        rows = [RolloutRow(d.rollout, d.rank, d.s_vis, d.cost, sel.selection.eps, d.status, d.reason)
                for d in sel.selection.decisions]
        plain_ms = _median_ms(lambda: gallery_image(rs_frames, rows, 0, None), 20)

        def badges():
            ex = explain(sel, prog)
            b = {w.rollout: badge(w) for w in ex.rollouts}
            gallery_image(rs_frames, rows, 0, None, b)

        badges_ms = _median_ms(badges, 20)
        store = root / "store"
        store.mkdir()
        src = Path(out["session"])
        for i in range(copies):
            sid = f"{src.name[:-4]}{i:04x}"
            dst = store / sid
            shutil.copytree(src, dst)
            m = json.loads((dst / "manifest.json").read_text())
            m["session_id"] = sid
            (dst / "manifest.json").write_text(json.dumps(m))
        t0 = time.perf_counter()  # every session loaded and triaged (no shortcut for a successful one)
        results = [triage(load_stored(d, stages=TRIAGE_STAGES)) for d in sorted(store.iterdir())]
        triage_s = time.perf_counter() - t0
        failed = sum(1 for t in results if t.mode is not None)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {"explain_ms": round(explain_ms, 3), "gallery_plain_ms": round(plain_ms, 3),
            "badges_ms": round(badges_ms, 3), "badges_over_plain": round(badges_ms / max(plain_ms, 1e-9), 2),
            "triage_100_s": round(triage_s, 2), "triaged_sessions": len(results), "triaged_failed": failed,
            "n_rollouts": n_rollouts, "n_frames": n_frames, "targets": TARGETS}


def format_bench_review(r: dict[str, Any]) -> str:
    t = r["targets"]
    return "\n".join([
        f"explain (in-process, N={r['n_rollouts']}): {r['explain_ms']:.2f} ms (target < {t['explain_ms']:.0f} ms)",
        f"gallery badges after selection: {r['badges_ms']:.2f} ms (target < {t['badges_ms']:.0f} ms); the gallery "
        f"without badges {r['gallery_plain_ms']:.2f} ms, ratio {r['badges_over_plain']:.2f}",
        f"triage of a {r['triaged_sessions']}-session store, each loaded in full ({r['triaged_failed']} triaged as "
        f"failed): {r['triage_100_s']:.2f} s "
        f"(target < {t['triage_100_s']:.0f} s)"])
