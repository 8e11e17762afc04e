"""The tabletop world: determinism, serialisation, camera, depth and masks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.core.config import TASKS as CONFIG_TASKS
from pipeline.sim import TASKS, WorldSpec, make_world, observe


def test_tasks_match_config():
    assert TASKS == CONFIG_TASKS


@pytest.mark.parametrize("task", TASKS)
def test_world_deterministic_and_round_trips(task):
    a, b = make_world(task, 7), make_world(task, 7)
    assert a == b
    d = json.loads(json.dumps(a.to_dict()))
    assert WorldSpec.from_dict(d) == a
    assert WorldSpec.from_dict(d).to_dict() == a.to_dict()
    assert make_world(task, 8) != a
    oa, ob = observe(a), observe(b)
    assert np.array_equal(oa.rgb, ob.rgb) and np.array_equal(oa.depth, ob.depth)
    assert not np.array_equal(observe(make_world(task, 8)).rgb, oa.rgb)


@pytest.mark.parametrize("task", TASKS)
def test_observation_masks_names_and_grasp_object(task):
    w = make_world(task, 0)
    obs = observe(w)
    assert obs.backend == "embedded:sim-tabletop" and obs.task == task
    assert obs.rgb.shape == (240, 320, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth.dtype == np.float32 and obs.instance_masks.dtype == np.int32
    ids = set(np.unique(obs.instance_masks)) - {0}
    marks = 1 if "target_xy" in w.params else 0  # place-securely's painted target has its own instance
    assert ids == set(obs.instance_names) == set(range(1, len(w.objects) + 1 + marks))
    assert w.grasp_object in obs.instance_names.values()
    for iid in ids:  # every object is clearly visible
        assert (obs.instance_masks == iid).sum() > 150
    assert obs.instruction == w.instruction and len(obs.instruction) > 10


def test_table_depth_matches_ray_plane_distance():
    w = make_world("stack", 0, width=160, height=120)
    obs = observe(w)
    cam = w.camera
    K, T = cam.K, cam.T_world_cam
    for u, v in [(80, 60), (5, 5), (150, 110)]:
        d = T[:3, :3] @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
        z_expected = -T[2, 3] / d[2]  # ray parameter with d_cam.z = 1 is the z-depth
        if obs.instance_masks[v, u] == 0:
            assert abs(obs.depth[v, u] - z_expected) < 1e-3


def test_object_depth_matches_box_top():
    w = make_world("stack", 0)
    obs = observe(w)
    o = w.obj("red_block")
    top = o.pose[:3, 3] + [0.0, 0.0, o.height()]
    pc = np.linalg.inv(w.camera.T_world_cam) @ np.append(top, 1.0)
    u = int(round(w.camera.K[0, 0] * pc[0] / pc[2] + w.camera.K[0, 2]))
    v = int(round(w.camera.K[1, 1] * pc[1] / pc[2] + w.camera.K[1, 2]))
    assert obs.instance_masks[v, u] == o.instance_id
    assert abs(obs.depth[v, u] - pc[2]) < 0.005  # the top face at the projected top centre
    # The camera is a proper rotation and looks down at the table.
    R = w.camera.T_world_cam[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert R[2, 2] < -0.5


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="unknown task"):
        make_world("juggle", 0)
