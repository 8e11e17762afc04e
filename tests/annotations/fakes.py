"""Fake trials for the annotation and report tests: a small store, two annotators (numbers in the tests)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from emboalign_viz.store.annotations import Annotation, AnnotationStore
from emboalign_viz.store.sessions import SessionStore
from pipeline.core.config import PipelineConfig
from pipeline.core.types import Verdict


def _verdict(store_session, source: str, success: bool) -> None:
    store_session.add_verdict(Verdict(success=success, source=source, details={}, reason=f"{source} check"))


@pytest.fixture(scope="module")
def trials_store(tmp_path_factory):
    """Returns (root, {name: session_id}).

    Real trials (outcome, why):
      s1 stack  kinematic success; alice failure/depth then failure/video (latest), bob failure/video -> failure, video
      s2 stack  kinematic success, no labels                                         -> success
      s3 press  kinematic failure; alice success                                     -> success (human over machine)
      s4 hammer real-robot failure then kinematic success, no labels                 -> failure (real robot outranks), unlabelled
      s5 pour   no verdict; alice failure/vlm                                        -> failure, vlm
      s6 open   nothing                                                              -> not reported
      s7 place  kinematic success then human verdict failure                         -> failure (human verdict), unlabelled
      s8 press  alice success, bob failure/depth (a tie)                             -> failure, depth
    Benchmark (tag "benchmark", with benchmark.json):
      b1 stack  kinematic success; variants c-only F, video-only F, +sel T, +opt T
      b2 pour   kinematic failure; variants c-only T, video-only F, +sel F, +opt F
    """
    root = tmp_path_factory.mktemp("store")
    store = SessionStore(root)
    ids = {}

    def make(name, task, tags=()):
        s = store.create(PipelineConfig(task=task, seed=len(ids)), f"do {task}", tags, task=task)
        ids[name] = s.session_id
        return s

    s = make("s1", "stack"); _verdict(s, "kinematic-sim", True)
    s = make("s2", "stack"); _verdict(s, "kinematic-sim", True)
    s = make("s3", "press"); _verdict(s, "kinematic-sim", False)
    s = make("s4", "hammer"); _verdict(s, "real-robot", False); _verdict(s, "kinematic-sim", True)
    make("s5", "pour")
    make("s6", "open-lid")
    s = make("s7", "place-securely"); _verdict(s, "kinematic-sim", True); _verdict(s, "human", False)
    make("s8", "press")
    variants = lambda c, v, sel, opt: {"variants": {  # noqa: E731
        "constraints-only": {"success": c, "reason": ""}, "video-only": {"success": v, "reason": ""},
        "+selection": {"success": sel, "reason": ""}, "+opt": {"success": opt, "reason": ""}}}
    s = make("b1", "stack", ("benchmark",)); _verdict(s, "kinematic-sim", True)
    s.save_json("benchmark.json", variants(False, False, True, True))
    s = make("b2", "pour", ("benchmark",)); _verdict(s, "kinematic-sim", False)
    s.save_json("benchmark.json", variants(True, False, False, False))

    ann = AnnotationStore(root)
    cfg = lambda name: store.open(ids[name]).manifest["config"]  # noqa: E731
    ann.add(Annotation(ids["s1"], "alice", "failure", "depth-estimation", note="depth looks off", params=cfg("s1")))
    ann.add(Annotation(ids["s1"], "alice", "failure", "video-generation-quality", rollout=3, frame=12,
                       note="block melts", params=cfg("s1")))
    other = replace(PipelineConfig(task="stack", seed=0), eps=0.5).to_dict()
    ann.add(Annotation(ids["s1"], "bob", "failure", "video-generation-quality", params=other))
    ann.add(Annotation(ids["s3"], "alice", "success", params=cfg("s3")))
    ann.add(Annotation(ids["s5"], "alice", "failure", "vlm-keypoint-referring", note="labels 3 and 4 overlap",
                       params=cfg("s5")))
    ann.add(Annotation(ids["s8"], "alice", "success", params=cfg("s8")))
    ann.add(Annotation(ids["s8"], "bob", "failure", "depth-estimation", note="depth looks off", params=cfg("s8")))
    return root, ids
