"""Triage: each rule on a trial built to show one cause (the bench's injections on a small trial), the
embedded programs' docstrings naming what they read, and `emboalign-viz triage` on stored sessions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from emboalign_viz.bench.triage import RadialWarpDepth, inject, wrong_keypoint_program
from emboalign_viz.review.live import stored_from_trial as _stored
from emboalign_viz.review.signals import grasp_hold, grasped_surface, object_motion, program_refs
from emboalign_viz.review.triage import _depth_rules, _retarget_rules, _video_rules, triage
from pipeline.core.config import TASKS, PipelineConfig
from pipeline.graph.trial import Trial

SMALL = dict(n_rollouts=6, n_frames=24)


@pytest.fixture(scope="module")
def base():
    from pipeline.sim import make_world

    cfg = PipelineConfig(task="stack", seed=0, **SMALL)
    t = Trial(cfg, world=make_world("stack", 0, cfg.width, cfg.height))
    t.run_all()
    yield t
    t.close()


def _modes(evidence):
    return {e.mode for e in evidence}


def test_depth_rule_fires_on_depth_beyond_affine_and_not_on_the_clean_trial(base):
    clean = _depth_rules(_stored(base, "clean"))
    assert max((e.score for e in clean), default=0.0) < 0.3
    t = Trial(base.config, world=base.world)
    try:
        t.sim_private = base.sim_private
        t.backends.depth = RadialWarpDepth(t.backends.depth, a=0.08, drift=0.10)
        t.run_all(until="selection")
        ev = _depth_rules(_stored(t, "warped"))
    finally:
        t.close()
    assert ev and max(e.score for e in ev) >= 0.5, [e.text for e in ev]
    assert all(e.mode == "depth-estimation" and e.stage == "depth" for e in ev)
    assert any("cm" in e.text for e in ev)


@pytest.mark.parametrize("task", TASKS)
def test_embedded_programs_name_every_object_they_read(task):
    from pipeline.sim import make_world

    cfg = PipelineConfig(task=task, seed=5, **SMALL)
    with Trial(cfg, world=make_world(task, 5, cfg.width, cfg.height)) as t:
        t.run_all(until="constraints")
        refs = program_refs(t.program, t.outputs["keypoints"], t.outputs["observation"].instance_names)
        assert refs and all(r.reads for r in refs)
        assert [r.constraint for r in refs if r.unnamed_reads or r.background_reads or r.odd_in_group] == []
        # a keypoint number its docstring names is one the code reads
        assert [r.constraint for r in refs if any(k not in r.reads for k in r.named_keypoints)] == []
        rng = np.random.default_rng(0)
        src, name, k, k2 = wrong_keypoint_program(t.program.source, t.program, t.outputs["keypoints"],
                                                  t.outputs["observation"].instance_names, rng)
        t.set_program(src)
        bad = {r.constraint: r for r in program_refs(t.program, t.outputs["keypoints"],
                                                     t.outputs["observation"].instance_names)}
        r = bad[name]
        flagged = k2 in r.unnamed_reads + r.background_reads or any(k2 == k for k, _ in r.odd_in_group)
        named = t.outputs["keypoints"].object_names[k2] in r.named_objects
        assert k2 in r.reads and (flagged or named)  # flagged, unless its docstring names that object too


def test_referring_injection_is_triaged_as_keypoint_referring(base):
    t, what = inject(base, "referring", np.random.default_rng(1))
    try:
        tri = triage(_stored(t, "referring"))
    finally:
        t.close()
    assert "reads keypoint" in what
    if tri.outcome == "success":
        pytest.skip(f"the wrong keypoint did not make this trial fail ({what})")
    assert tri.mode == "vlm-keypoint-referring", (what, tri.summary, tri.scores)
    assert tri.evidence[0].keypoints and tri.evidence[0].stage == "constraints"


def test_grasp_rule_measures_the_offset_it_was_given(base):
    from dataclasses import replace

    g, obs = base.outputs["grasp"], base.outputs["observation"]
    off, lo, hi, n = grasp_hold(g, grasped_surface(g, obs))
    assert off < 0.01 and lo < 0 < hi and n > 20  # the sampler's grasp closes on the object's middle
    T = np.array(g.T_world_grasp)
    T[:3, 3] += 0.03 * T[:3, 0]
    off2, *_ = grasp_hold(replace(g, T_world_grasp=T), grasped_surface(g, obs))
    assert off2 == pytest.approx(0.03 + off, abs=0.012)
    moved = dict(_stored(base, "moved").outputs)
    moved["grasp"] = replace(g, T_world_grasp=T)
    from emboalign_viz.review.stored import StoredTrial

    st = StoredTrial(**{**_stored(base, "moved").__dict__, "outputs": moved})
    ev = _retarget_rules(st, "failure", 0.0)
    assert any(e.stage == "grasp" and e.score >= 0.6 for e in ev)
    assert not any(e.stage == "grasp" for e in _retarget_rules(_stored(base, "clean"), "failure", 0.0))


def test_defect_forced_through_selection_is_blamed_on_the_video(base):
    t, what = inject(base, "defect", np.random.default_rng(2))
    try:
        st = _stored(t, "defect")
        ev = _video_rules(st, {}, 0.0)
        tri = triage(st)
    finally:
        t.close()
    assert "forced through selection" in what
    assert any(e.stage == "selection" and "does not do the task" in e.text for e in ev) or \
        any("moves" in e.text for e in ev)
    if tri.outcome != "success":
        assert tri.mode == "video-generation-quality", (what, tri.summary, tri.scores)


def test_a_successful_trial_is_not_triaged(base):
    tri = triage(_stored(base, "clean"))
    if tri.outcome == "success":
        assert tri.mode is None and tri.evidence == () and tri.confidence == 1.0
    else:
        assert tri.mode is not None and 0 < tri.confidence <= 1 and tri.evidence


def test_triage_cli_on_a_session_and_a_store(tmp_path, capsys):
    from emboalign_viz.cli.main import main
    from emboalign_viz.runner import run_headless

    cfg = PipelineConfig(task="stack", seed=0, **SMALL)
    run_headless(replace_eps(cfg, 1e-9), store=tmp_path, rerun=False)  # accepts nothing
    run_headless(cfg, store=tmp_path, rerun=False)
    assert main(["triage", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = {r["session"]: r for r in out["sessions"]}
    assert len(rows) == 2
    nothing = [r for r in rows.values() if r["outcome"] == "nothing-accepted"]
    assert len(nothing) == 1 and nothing[0]["mode"] in ("video-generation-quality", "vlm-keypoint-referring")
    assert nothing[0]["evidence"] and nothing[0]["evidence"][0]["stage"]
    one = next(iter(rows.values()))["session"]
    assert main(["triage", str(tmp_path / one)]) == 0
    assert one in capsys.readouterr().out


def replace_eps(cfg, eps):
    from dataclasses import replace

    return replace(cfg, eps=eps)


def _with(base_trial, **outputs):
    from dataclasses import replace as dc_replace

    st = _stored(base_trial, "built")
    return dc_replace(st, outputs={**st.outputs, **outputs})


def _failed_execution(base_trial, checks=("built for the test",), **record):
    from dataclasses import replace as dc_replace

    ex = base_trial.outputs["execute"]
    details = {**ex.verdict.details, "checks": [{"passed": False, "text": c} for c in checks]}
    verdict = dc_replace(ex.verdict, success=False, reason="failed: " + "; ".join(checks), details=details)
    return dc_replace(ex, verdict=verdict, record={**ex.record, **record})


def test_execute_rules_name_a_grasp_that_held_nothing_and_a_gripper_that_hit(base):
    why = "the TCP is 2.0 cm outside green_block"
    ex = _failed_execution(base, checks=(f"no grasp: {why}",),
                           grasp={"attached": False, "why": why, "object": "green_block"})
    tri = triage(_with(base, execute=ex))
    assert tri.mode == "retargeting-failure"
    assert any(e.stage == "execute" and "closed on nothing" in e.text and "2.0 cm outside" in e.text
               for e in tri.evidence)
    # a task that pushes without holding (the executor passes its grasp check): not evidence
    pushed = _failed_execution(base, checks=("arm pressed to 9.1 deg from closed",),
                               grasp={"attached": False, "why": "pushed, not held", "object": "green_block"})
    assert not any("closed on nothing" in e.text for e in _retarget_rules(_with(base, execute=pushed), "failure", 0.0))
    hit = {"kind": "penetration", "a": "gripper", "b": "red_block", "max_depth": 0.012, "t_s": 1.5, "pose": 20.0}
    ev = _retarget_rules(_with(base, execute=_failed_execution(base, contacts=[hit])), "failure", 0.0)
    assert any("gripper itself enters red_block by 12 mm" in e.text for e in ev)
    small = dict(hit, max_depth=0.004)  # within the executor's own 5 mm rule: not evidence
    ev = _retarget_rules(_with(base, execute=_failed_execution(base, contacts=[small])), "failure", 0.0)
    assert not any("gripper itself" in e.text for e in ev)


def test_a_plan_that_keeps_the_constraints_and_still_fails_points_at_the_constraints(base):
    sel = base.outputs["selection"]
    acc = sel.selection.accepted
    if acc is None or sel.cost(acc).total > 0.01 or np.sum(base.outputs["optimize"].trace.constraint_costs[-1]) > 0.01:
        pytest.skip("this base's plan does not keep the constraints")
    ex = _failed_execution(base, grasp={"attached": True, "why": "", "object": "green_block"}, contacts=[])
    tri = triage(_with(base, execute=ex))
    assert tri.mode == "vlm-keypoint-referring" and "the grasp held, yet the task failed" in tri.evidence[0].text
    assert tri.scores["retargeting-failure"] < tri.scores["vlm-keypoint-referring"]


def test_nothing_accepted_is_blamed_on_the_video_and_other_is_the_floor(base):
    from dataclasses import replace as dc_replace

    sel = base.outputs["selection"]
    none = dc_replace(sel, selection=dc_replace(sel.selection, accepted=None, eps=1e-12))
    st = _with(base, selection=none)
    st = dc_replace(st, outputs={k: v for k, v in st.outputs.items() if k not in ("grasp", "retarget", "optimize",
                                                                                "execute")}, verdict=None)
    tri = triage(st)
    assert tri.outcome == "nothing-accepted" and tri.mode == "video-generation-quality"
    assert "meets eps" in tri.evidence[0].text and tri.scores["other"] == 0.3
    # the accepted rollout moving another object than the program grasps
    kp = base.outputs["keypoints"]
    lifted = base.outputs["depth"]
    tr = lifted.get(sel.selection.accepted) if sel.selection.accepted is not None else lifted.tracks[0]
    ids = np.asarray(kp.instance_ids)
    g = ids[base.program.grasp_keypoint]
    xyz = np.array(tr.xyz)
    xyz[:, ids == g] = xyz[0, ids == g]  # the grasped object stays where it was ...
    xyz[:, ids != g] += np.linspace(0, 0.1, xyz.shape[0])[:, None, None] * np.array([1.0, 0, 0])  # ... another moves
    moved = dc_replace(lifted, tracks=tuple(dc_replace(t, xyz=xyz) if t.rollout == tr.rollout else t
                                           for t in lifted.tracks))
    acc_sel = dc_replace(sel, selection=dc_replace(sel.selection, accepted=tr.rollout))
    motions = {tr.rollout: object_motion(moved.get(tr.rollout), kp)}
    ev = _video_rules(_with(base, depth=moved, selection=acc_sel), motions, 0.0)
    assert any("moves" in e.text and "not" in e.text and e.score >= 0.7 for e in ev)


def test_bench_triage_scores_the_triage_against_the_injected_causes(monkeypatch):
    """The bench's bookkeeping on a stand-in triage that always says "depth": it agrees only with the
    depth trials that failed, the clean controls it calls failures are misses, and trials whose cause
    did not make them fail are left out of the matrix."""
    import emboalign_viz.bench.triage as bt
    from emboalign_viz.review.triage import Triage

    def fake(stored):
        ex = stored.get("execute")
        if ex is not None and ex.verdict.success:
            return Triage(stored.label, "success", None, 1.0, (), {}, "")
        return Triage(stored.label, "failure", "depth-estimation", 0.5, (), {}, "")

    monkeypatch.setattr(bt, "triage", fake)
    r = bt.bench_triage(tasks=("stack",), seeds=(0,), bases=1, quiet=True)
    assert r["bases"] == 1 and r["trials_all"] == 5 and set(r["confusion"]) == set(bt.CAUSES)
    judged = [row for row in r["rows"] if not (row["cause"] != "clean" and row["outcome"] == "success")]
    assert r["trials"] == len(judged) and r["injected_but_succeeded"] == 5 - len(judged)
    agree = [row["cause"] for row in judged if row["agree"]]
    assert set(agree) <= {"depth", "clean"}
    assert r["agreement"] == pytest.approx(len(agree) / len(judged))
    assert sum(sum(v.values()) for v in r["confusion"].values()) == len(judged)
    assert "agreement" in bt.format_bench_triage(r)
