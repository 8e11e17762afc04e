"""`report`: the machine's suggested failure mode beside the human labels, and how often they agree."""

from __future__ import annotations

from emboalign_viz.report.build import build_report
from emboalign_viz.report.render import to_markdown
from emboalign_viz.runner import run_headless
from emboalign_viz.store.annotations import Annotation, AnnotationStore
from pipeline.core.config import PipelineConfig

NEVER = 'def never(end_effector, keypoints):\n    """Never satisfied."""\n    return 1.0\n'


def test_report_counts_suggested_and_human_modes_apart(tmp_path):
    prog = tmp_path / "never.py"
    prog.write_text(NEVER)
    store = tmp_path / "store"
    cfg = PipelineConfig(task="stack", seed=0, n_rollouts=3, n_frames=24)
    a = run_headless(cfg, store=store, rerun=False, program=prog)  # nothing accepted
    b = run_headless(cfg, store=store, rerun=False, program=prog)
    ann = AnnotationStore(store)
    ida, idb = (r["session"].rsplit("/", 1)[-1] for r in (a, b))
    ann.add(Annotation(ida, "alice", "failure", "video-generation-quality"))
    ann.add(Annotation(idb, "alice", "failure", "depth-estimation"))
    rep = build_report(store)
    by = {t.session_id: t for t in rep.trials}
    assert by[ida].suggested == by[idb].suggested == "video-generation-quality"
    assert 0 < by[ida].suggested_confidence <= 1
    sa = rep.suggestions
    assert (sa.both, sa.agree, sa.agreement) == (2, 1, 0.5)
    assert sa.suggested["video-generation-quality"] == 2 and sa.human["depth-estimation"] == 1
    assert sa.matrix["depth-estimation"]["video-generation-quality"] == 1
    md = to_markdown(rep)
    assert "## Machine suggestions and human labels" in md and "**50%** (1 of 2)" in md
    assert rep.to_dict()["suggestions"]["agreement"] == 0.5
    assert by[ida].failure_mode == "video-generation-quality"  # the human label decides, not the suggestion
