"""Keypoint proposal on instance masks and the annotated image."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.depth.lifting import project
from pipeline.keypoints.proposal import KeypointConfig, annotate_keypoints, propose_keypoints
from tests.perception import _synth as S


def test_proposal_numbers_left_to_right_and_back_projects():
    obs = S.tabletop_observation()
    kp = propose_keypoints(obs)
    assert kp.backend == "embedded:mask-proposal"
    assert kp.count == kp.xyz.shape[0] == len(kp.kinds) == len(kp.object_names) == kp.instance_ids.shape[0]
    assert np.all(np.diff(kp.uv[:, 0]) >= 0), "numbered left to right"
    for i in range(kp.count):
        u, v = np.rint(kp.uv[i]).astype(int)
        assert obs.instance_masks[v, u] == kp.instance_ids[i], "each keypoint lies on its own mask"
    names = dict(zip(kp.instance_ids.tolist(), kp.object_names))
    assert names == {3: "red_block", 7: "green_block"}
    per_obj = {i: [k for k, j in zip(kp.kinds, kp.instance_ids) if j == i] for i in (3, 7)}
    for kinds in per_obj.values():
        assert kinds.count("interior") == 2 and kinds.count("extremum") == 4
    # Back-projection: the keypoint reprojects onto its pixel with the depth of the box top.
    uv, z = project(kp.xyz, obs.camera)
    np.testing.assert_allclose(uv, kp.uv, atol=1e-6)
    for i in range(kp.count):
        u, v = np.rint(kp.uv[i]).astype(int)
        assert z[i] == pytest.approx(obs.depth[v, u], abs=0.01)
    assert kp.annotated_rgb.shape == obs.rgb.shape and not np.array_equal(kp.annotated_rgb, obs.rgb)


def test_extrema_are_the_mask_extremes():
    obs = S.tabletop_observation()
    kp = propose_keypoints(obs, KeypointConfig(interior_per_mask=0, extremum_inset_px=0))
    uv = kp.uv[kp.instance_ids == 3]
    assert uv[:, 1].min() == 80 and uv[:, 1].max() == 129
    assert uv[:, 0].min() == 60 and uv[:, 0].max() == 119
    # By default they sit just inside the silhouette, by the inset.
    kp = propose_keypoints(obs, KeypointConfig(interior_per_mask=0))
    uv = kp.uv[kp.instance_ids == 3]
    assert uv[:, 1].min() == 82 and uv[:, 1].max() == 127
    assert uv[:, 0].min() == 62 and uv[:, 0].max() == 117


def test_small_masks_skipped_and_max_keypoints_respected():
    obs = S.tabletop_observation()
    masks = obs.instance_masks.copy()
    masks[200:204, 20:24] = 9  # 16 px
    obs = dataclasses.replace(obs, instance_masks=masks, instance_names={**obs.instance_names, 9: "crumb"})
    kp = propose_keypoints(obs, KeypointConfig(min_mask_px=20))
    assert 9 not in kp.instance_ids
    kp = propose_keypoints(obs, KeypointConfig(max_keypoints=5))
    assert kp.count == 5
    # Interior samples come first in the round-robin over masks.
    assert sum(k == "interior" for k in kp.kinds) == 4


def test_proposal_is_deterministic_and_checks_shapes():
    obs = S.tabletop_observation()
    a, b = propose_keypoints(obs), propose_keypoints(obs)
    np.testing.assert_array_equal(a.uv, b.uv)
    bad = dataclasses.replace(obs, depth=obs.depth[:10])
    with pytest.raises(ValueError, match="obs.depth should have shape"):
        propose_keypoints(bad)


def test_annotation_flags_crowded_labels():
    rgb = np.full((120, 160, 3), 90, np.uint8)
    uv = np.array([[20.0, 20.0], [24.0, 22.0], [100.0, 60.0], [140.0, 100.0]])
    out, crowded = annotate_keypoints(rgb, uv)
    assert crowded == ((0, 1),)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    # A white box with a red number at each keypoint.
    patch = out[52:68, 92:108].reshape(-1, 3)
    assert (patch == 255).all(axis=1).any()
    assert ((patch[:, 0] > 150) & (patch[:, 1] < 100) & (patch[:, 2] < 100)).any()
    assert np.array_equal(rgb, np.full((120, 160, 3), 90, np.uint8)), "input not modified"
    _, none = annotate_keypoints(rgb, np.zeros((0, 2)))
    assert none == ()
