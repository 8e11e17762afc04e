"""The stage graph: next step, run all, reuse and invalidation after edits, failure handling."""

from __future__ import annotations

import pytest

from pipeline.core.config import PipelineConfig
from pipeline.core.types import STAGES
from pipeline.graph.trial import Trial

SMALL = dict(n_rollouts=6, n_frames=24)


@pytest.fixture(scope="module")
def trial():
    t = Trial(PipelineConfig(task="stack", seed=0, **SMALL))
    t.run_all()
    yield t
    t.close()


def test_run_all_reaches_every_stage(trial):
    states = {s: trial.state(s) for s in STAGES}
    assert states["observation"] == "done"
    for s in ("keypoints", "constraints", "rollouts", "plausibility", "tracking", "depth", "selection"):
        assert states[s] == "done", (s, trial.records[s])
    for s in STAGES:
        assert trial.records[s].backend or states[s] == "skipped", s
        assert trial.records[s].duration_s >= 0.0
    assert trial.next_stage() is None


def test_selection_lifts_in_svis_order_and_stops(trial):
    sel = trial.outputs["selection"].selection
    order = list(sel.order)
    s_vis = trial.outputs["plausibility"].plausibility.s_vis
    assert order == sorted(range(len(s_vis)), key=lambda i: (s_vis[i], i))
    lifted = list(sel.lifted_order)
    assert lifted == order[: len(lifted)]  # lifted in s_vis order, a prefix of the ranking
    if sel.accepted is not None:
        assert lifted[-1] == sel.accepted  # stops at the first accepted one
        below = [d for d in sel.decisions if d.rank > order.index(sel.accepted)]
        assert all(d.status == "not-lifted" and "never lifted" in d.reason for d in below)
    lifted_tracks = {t.rollout for t in trial.outputs["depth"].tracks}
    assert lifted_tracks == set(lifted)


def test_eps_edit_reuses_upstream(trial):
    stale = trial.set_config(eps=trial.config.eps * 0.5 + 1e-9)
    assert "selection" in stale
    for s in ("observation", "rollouts", "plausibility", "tracking", "depth", "keypoints", "constraints"):
        assert s not in stale
        assert trial.state(s) in ("done", "reused")
    recs = trial.run_all()
    by = {r.stage: r for r in recs}
    for s in ("plausibility", "tracking", "depth"):
        assert by[s].state == "reused", by[s]
    assert by["selection"].state == "done"


def test_program_edit_invalidates_costs_not_rollouts(trial):
    prog = trial.program
    v0 = prog.version
    new = trial.set_program(prog.source + "\n\ndef path_extra(end_effector, keypoints):\n"
                            '    """The gripper stays above the table."""\n'
                            "    return 0.0 - end_effector[2]\n")
    assert new.version == v0 + 1 and new.parent_version == v0
    assert [p.version for p in trial.programs][-2:] == [v0, v0 + 1]
    assert trial.state("selection") == "stale"
    assert trial.state("rollouts") == "done" or trial.state("rollouts") == "reused"
    recs = {r.stage: r for r in trial.run_all()}
    assert recs["rollouts"].state == "reused" and recs["selection"].state == "done"
    assert "path_extra" in trial.outputs["selection"].costs[0].per_constraint


def test_unsatisfiable_program_accepts_nothing_and_skips_downstream():
    src = ('def stage1_subgoal_constraint1(end_effector, keypoints):\n'
           '    """Never satisfied."""\n'
           '    return 1.0\n')
    with Trial(PipelineConfig(task="stack", seed=1, **SMALL)) as t:
        t.set_program(src, origin="import", metadata={"grasp_keypoint": 0})
        t.run_all()
        sel = t.outputs["selection"].selection
        assert sel.accepted is None
        assert all(d.status == "rejected" for d in sel.decisions)
        assert all("stage1_subgoal_constraint1" in d.reason for d in sel.decisions)
        for s in ("grasp", "retarget", "optimize", "execute"):
            assert t.state(s) == "skipped", s
        # --fallback min-cost takes the cheapest instead
        t.set_config(fallback="min-cost")
        t.run_all()
        sel = t.outputs["selection"].selection
        assert sel.accepted is not None
        assert [d for d in sel.decisions if d.rollout == sel.accepted][0].status == "fallback"


def test_broken_constraint_is_marked_and_the_run_continues():
    with Trial(PipelineConfig(task="stack", seed=0, **SMALL)) as t:
        t.run_all(until="constraints")
        src = t.program.source + ("\n\ndef stage1_path_constraint9(end_effector, keypoints):\n"
                                  '    """Hostile."""\n'
                                  "    import os\n"
                                  "    return 0.0\n")
        prog = t.set_program(src)
        bad = [c for c in prog.constraints if c.name == "stage1_path_constraint9"]
        assert bad and bad[0].error
        t.run_all(until="selection")
        assert t.state("selection") == "done"
        mask = t.scope_mask()
        j = prog.names.index("stage1_path_constraint9")
        assert not mask[:, j].any()


def test_bad_config_is_refused_with_the_field():
    with pytest.raises(ValueError, match="config.task"):
        Trial(PipelineConfig(task="juggle"))
    with pytest.raises(ValueError, match="config.eps"):
        Trial(PipelineConfig(eps=-1.0))
    with pytest.raises(ValueError, match="config.n_rollouts"):
        Trial(PipelineConfig(n_rollouts=0))
