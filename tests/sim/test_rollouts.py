"""The simulated VGM: determinism, defect mix, first frames, disappearance, private data."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from pipeline.core.context import Cancelled, StageContext
from pipeline.sim import TASKS, SimPrivate, generate_rollouts, make_world, observe, rendered_depth
from pipeline.sim._render import renderer_for
from pipeline.sim._rollouts import default_labels, simulate_truth
from pipeline.sim._script import DEFECTS


def test_same_seed_same_frames_bit_for_bit():
    w = make_world("stack", 3)
    a, pa = generate_rollouts(w, n=3, t=8, seed=5)
    b, pb = generate_rollouts(make_world("stack", 3), n=3, t=8, seed=5)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert pa.to_dict() == pb.to_dict()
    c, _ = generate_rollouts(w, n=3, t=8, seed=6)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
    assert len(a) == 3 and a[0].shape == (8, 240, 320, 3) and a[0].dtype == np.uint8


def test_default_mix_has_every_defect_and_half_clean():
    w = make_world("pour", 0)
    vids, priv = generate_rollouts(w, n=16, t=2, seed=0)
    labels = priv.labels
    assert len(labels) == 16 and len(vids) == 16
    assert labels.count("clean") == 8
    assert set(DEFECTS) <= set(labels)
    assert labels != tuple(sorted(labels))  # shuffled
    assert default_labels(16, np.random.default_rng(1)) != default_labels(16, np.random.default_rng(2))


@pytest.mark.parametrize("task", TASKS)
def test_first_frame_is_the_observation_and_frames_move(task):
    w = make_world(task, 3)
    obs = observe(w)
    vids, priv = generate_rollouts(w, n=3, t=6, seed=3)
    for v in vids:
        assert np.array_equal(v[0], obs.rgb)
        assert np.abs(v[3].astype(int) - v[0].astype(int)).mean() > 0.5


def test_disappearance_removes_the_objects_pixels():
    w = make_world("stack", 0)
    priv = simulate_truth(w, 16, 24, seed=0)
    i = priv.labels.index("disappearance")
    truth = priv.rollouts[i]
    name, k = truth.params["object"], truth.params["frame"]
    iid = w.obj(name).instance_id
    r = renderer_for(w)
    before = r.render(truth.frame_state(k - 1))[2]
    after = r.render(truth.frame_state(len(truth.gain) - 1))[2]
    assert (before == iid).sum() > 100
    assert (after == iid).sum() == 0


def test_sim_private_round_trips_and_depth_rerenders():
    w = make_world("open-lid", 2)
    vids, priv = generate_rollouts(w, n=2, t=6, seed=1)
    d = json.loads(json.dumps(priv.to_dict()))
    back = SimPrivate.from_dict(d)
    assert back.to_dict() == priv.to_dict() and back.labels == priv.labels
    depth = rendered_depth(w, back, 1)
    assert depth.shape == (6, 240, 320) and depth.dtype == np.float32
    assert np.array_equal(depth[0], observe(w).depth)
    assert np.array_equal(depth, rendered_depth(w, priv, 1))


def test_progress_and_cancellation():
    w = make_world("press", 0)
    seen = []
    generate_rollouts(w, n=2, t=2, ctx=StageContext(on_progress=lambda f, s: seen.append((f, s))))
    assert seen[0] == (0.0, "rollout 1/2") and seen[-1][0] == 1.0
    ev = threading.Event()
    ev.set()
    with pytest.raises(Cancelled):
        generate_rollouts(w, n=2, t=2, ctx=StageContext(cancel_event=ev))
