"""The Annotate tab's machine suggestion: shown apart and marked, pre-filled only while the author has no
label of their own, and the label the annotator saves is theirs."""

from __future__ import annotations

from emboalign_viz.app.restore import trial_from_session
from emboalign_viz.app.server import serve
from emboalign_viz.app.state import AppState
from emboalign_viz.runner import run_headless
from emboalign_viz.store import Session
from emboalign_viz.store.annotations import FAILURE_MODE_LABELS, AnnotationStore
from pipeline.core.config import PipelineConfig

NEVER = 'def never(end_effector, keypoints):\n    """Never satisfied."""\n    return 1.0\n'


def test_suggestion_prefills_and_the_human_label_counts(tmp_path, server):
    prog = tmp_path / "never.py"
    prog.write_text(NEVER)
    out = run_headless(PipelineConfig(task="stack", seed=0, n_rollouts=3, n_frames=24), store=tmp_path / "s",
                       rerun=False, program=prog)
    session = Session.load(out["session"])
    state = AppState(trial_from_session(session), session)
    app = serve(state, server, url="")
    try:
        panel = app.view_for_server().annotate
        tri = panel.suggestion.triage
        assert tri is not None and tri.mode == "video-generation-quality" and tri.outcome == "nothing-accepted"
        text = panel.suggestion.text.content
        assert "Machine suggestion" in text and "(not a label)" in text and "confidence" in text
        assert panel.mode.value == FAILURE_MODE_LABELS[tri.mode]  # pre-filled
        assert "pre-filled from the machine suggestion" in panel.message.content
        panel.author.value = "alice"
        panel.mode.value = FAILURE_MODE_LABELS["depth-estimation"]  # the annotator disagrees
        assert panel.save() is not None
        got = AnnotationStore(session.path.parent).current(session.session_id)["alice"]
        assert got.failure_mode == "depth-estimation"
        panel.update()  # alice has a label now: her choice stays, the suggestion is still shown apart
        assert panel.mode.value == FAILURE_MODE_LABELS["depth-estimation"]
        assert "Machine suggestion" in panel.suggestion.text.content
    finally:
        app._stop.set()
        state.close()
