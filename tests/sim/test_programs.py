"""The recorded constraint programs: clean rollouts satisfy them, every defect violates one."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from pipeline.constraints.embedded import recorded_program
from pipeline.core.config import PipelineConfig
from pipeline.keypoints import propose_keypoints
from pipeline.sim import TASKS, make_world, observe
from pipeline.sim._rollouts import simulate_truth

from .helpers import compile_program, program_values, simple_keypoints


@pytest.mark.parametrize("task", TASKS)
def test_program_shape_and_metadata(task):
    w = make_world(task, 0)
    kp = simple_keypoints(observe(w))
    src, meta = recorded_program(w, kp)
    fns = compile_program(src)
    assert 5 <= len(fns) <= 12
    # stage 1 is the motion, stage 2 the end state where the goal must hold at every step
    assert any(n.startswith("stage1_path") for n in fns) and any(n.startswith("stage2_path") for n in fns)
    assert "def keypoint_distance_change(" in src and "keypoint_distance_change(keypoints" in src
    assert all(f.__doc__ and "\n" not in f.__doc__.strip() for f in fns.values())
    assert "import" not in src and "__" not in src
    g = meta["grasp_keypoint"]
    assert kp.object_names[g] == w.grasp_object and meta["grasp_keypoints"][0] == g
    assert meta["num_stages"] == 2 and len(meta["init_keypoint_positions"]) == kp.count
    assert meta["stage_bounds"][0] == 0.0 and 0.5 < meta["stage_bounds"][1] < 1.0 and meta["stage_bounds"][2] == 1.0
    ee = kp.xyz[g]
    assert all(np.isfinite(fn(ee, kp.xyz)) for fn in fns.values())


@pytest.mark.parametrize("seed,proposer", [(1, "simple"), (4, "simple"), (2, "proposal")])
@pytest.mark.parametrize("task", TASKS)
def test_clean_satisfies_and_defects_violate(task, seed, proposer):
    """On the world's true tracks: a clean rollout's cost is far below eps (a tenth of it, the rest is the
    tracking's margin; half of it with the crude test keypoints, whose roles are less exact: the stapler
    arm's front-to-back line is then up to 8 degrees off level when the arm is flat), every defect violates a constraint, and a misplaced result or the wrong
    object moved (physically plausible, so no plausibility score can see them) costs more than eps."""
    eps = PipelineConfig().eps
    w = make_world(task, seed)
    obs = observe(w)
    kp = simple_keypoints(obs) if proposer == "simple" else propose_keypoints(obs)
    src, meta = recorded_program(w, kp)
    priv = simulate_truth(w, 16, 48, seed=seed)
    for i, label in enumerate(priv.labels):
        vals = program_values(w, priv, i, kp, src, meta)
        cost = sum(program_values(w, priv, i, kp, src, meta, squared_sum=True).values())
        if label == "clean":
            assert cost <= (0.1 if proposer == "proposal" else 0.5) * eps, (i, cost, vals)
        else:
            assert max(vals.values()) > 0, (i, label, vals)
        if label in ("misplacement", "wrong-object"):
            assert cost > eps, (i, label, cost, vals)


def test_keypoints_are_chosen_by_role_not_index():
    w = make_world("stack", 0)
    kp = simple_keypoints(observe(w))
    order = np.arange(kp.count)[::-1]
    shuffled = type(kp)(uv=kp.uv[order], xyz=kp.xyz[order], instance_ids=kp.instance_ids[order],
                        object_names=tuple(kp.object_names[i] for i in order), kinds=tuple(kp.kinds[i] for i in order),
                        annotated_rgb=kp.annotated_rgb, crowded=(), backend=kp.backend)
    _, m1 = recorded_program(w, kp)
    _, m2 = recorded_program(w, shuffled)
    assert order[m2["grasp_keypoint"]] == m1["grasp_keypoint"]


@pytest.mark.parametrize("task", TASKS)
def test_the_program_reads_only_the_task_and_the_keypoints(task):
    """What a VLM has: the instruction and the keypoints. Without the world's objects and
    parameters the program is the same, character for character."""
    w = make_world(task, 3)
    kp = propose_keypoints(observe(w))
    blind = replace(w, objects=(), params={}, seed=-1)
    assert recorded_program(blind, kp) == recorded_program(w, kp)


def test_place_securely_aims_at_the_targets_own_keypoints():
    w = make_world("place-securely", 0)
    kp = propose_keypoints(observe(w))
    src, _ = recorded_program(w, kp)
    target = {i for i, n in enumerate(kp.object_names) if n == "target"}
    goal = src[src.index("def stage2_path_constraint1"):src.index("def stage2_path_constraint2")]
    used = {int(i) for i in re.findall(r"keypoints\[(\d+)\]", goal)}
    assert target and target <= used and used - target
