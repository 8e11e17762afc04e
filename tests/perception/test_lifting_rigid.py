"""Rigid lifting: each object's motion fitted in 3D from its lifted support points carries its keypoints."""

from __future__ import annotations

import numpy as np

from pipeline.core.types import DepthFit, Track2D
from pipeline.depth.completion import OCCLUDED, SEEN, complete_tracks
from pipeline.depth.lifting import lift, project
from pipeline.depth.rigid import fit_rigid_motions, lift_rigid
from tests.perception import _synth as S

T = 12
ID = 5


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _scene(seed: int = 0, noise: float = 0.0, scale_per_frame: float = 0.0):
    """A box's top face turning, tilting and moving: support points, keypoints, depth."""
    cam = S.camera()
    rng = np.random.default_rng(seed)
    centre = np.array([0.3, -0.66, 0.15])  # in the middle of the image, 0.9 m from the camera
    sup0 = centre + np.column_stack([rng.uniform(-0.04, 0.04, 40), rng.uniform(-0.04, 0.04, 40), np.zeros(40)])
    kp0 = centre + np.array([[-0.03, -0.03, 0], [0.03, -0.025, 0], [0.0, 0.035, 0], [0.01, 0.0, 0]])
    sup, kps = [], []
    for t in range(T):
        R = _rot("z", 0.03 * t) @ _rot("x", 0.05 * t)
        off = np.array([0.004, 0.002, 0.003]) * t
        s = 1.0 + scale_per_frame * t
        sup.append((sup0 - centre) * s @ R.T + centre + off)
        kps.append((kp0 - centre) @ R.T + centre + off)
    sup, kps = np.array(sup), np.array(kps)
    suv = np.stack([project(p, cam)[0] for p in sup])
    kuv = np.stack([project(p, cam)[0] for p in kps])
    depth = np.zeros((T, S.H, S.W), np.float32)
    for t in range(T):
        for pts, uv in ((sup[t], suv[t]), (kps[t], kuv[t])):
            z = project(pts, cam)[1]
            for (u, v), zz in zip(np.rint(uv).astype(int), z):
                depth[t, v - 1:v + 2, u - 1:u + 2] = zz
    if noise:
        depth = np.where(depth > 0, depth * (1 + noise * rng.standard_normal(depth.shape)), 0).astype(np.float32)
    masks = np.where(depth[0] > 0, ID, 0).astype(np.int32)
    track2d = Track2D(rollout=0, uv=kuv, visible=np.ones((T, 4), bool), fb_error=np.zeros((T, 4)), backend="test",
                      support_uv=suv.astype(np.float32), support_visible=np.ones((T, 40), bool),
                      support_instance=np.full(40, ID, np.int32))
    return cam, depth, masks, track2d, kp0, kps


def _fit() -> DepthFit:
    return DepthFit(alpha=1.0, beta=0.0, residual_rmse=0.0, inlier_fraction=1.0,
                    residual_map=np.zeros((S.H, S.W), np.float32), space="depth")


def _lift_rigid(cam, depth, masks, track2d, kp0):
    t3 = lift(track2d, depth, _fit(), cam, backend="test")
    return lift_rigid(t3, track2d, depth, depth[0], masks, kp0, np.full(4, ID), cam, complete_tracks)


def test_keypoints_are_carried_by_the_fitted_motion():
    cam, depth, masks, track2d, kp0, truth = _scene()
    out = _lift_rigid(cam, depth, masks, track2d, kp0)
    err = np.linalg.norm(out.xyz - truth, axis=2)
    assert err.max() < 1e-3, err.max()  # a 31 degree tilt and a 14 degree turn, carried exactly
    assert out.valid.all() and (out.fill == SEEN).all()


def test_noisy_depth_is_averaged_over_the_support():
    cam, depth, masks, track2d, kp0, truth = _scene(seed=1, noise=0.005)
    out = _lift_rigid(cam, depth, masks, track2d, kp0)
    err = np.linalg.norm(out.xyz - truth, axis=2)
    single = np.linalg.norm(lift(track2d, depth, _fit(), cam).xyz - truth, axis=2)  # each keypoint alone
    assert np.median(err) < 2e-3 and err.max() < 5e-3, (np.median(err), err.max())
    assert np.median(err) < 0.7 * np.median(single)


def test_a_covered_keypoint_is_occluded_and_still_placed():
    cam, depth, masks, track2d, kp0, truth = _scene()
    depth = depth.copy()
    for t in (6, 7, 8):  # something 5 cm nearer over keypoint 0's pixel
        u, v = np.rint(track2d.uv[t, 0]).astype(int)
        depth[t, v - 2:v + 3, u - 2:u + 3] -= 0.05
    out = _lift_rigid(cam, depth, masks, track2d, kp0)
    assert not out.valid[6:9, 0].any() and (out.fill[6:9, 0] == OCCLUDED).all()
    assert out.valid[:6].all() and out.valid[9:].all() and out.valid[:, 1:].all()
    assert np.linalg.norm(out.xyz - truth, axis=2).max() < 1e-3


def test_a_deforming_object_has_no_rigid_fit_and_is_lifted_point_by_point():
    cam, depth, masks, track2d, kp0, _ = _scene(scale_per_frame=0.06)
    fits = fit_rigid_motions(track2d, depth, depth[0], masks, cam)
    assert fits.ok[:2].all() and not fits.ok[5:].any()
    out = _lift_rigid(cam, depth, masks, track2d, kp0)
    alone = complete_tracks(lift(track2d, depth, _fit(), cam), track2d, depth, np.full(4, ID), cam)
    np.testing.assert_allclose(out.xyz[5:], alone.xyz[5:])


def test_without_support_tracks_it_is_completion_alone():
    cam, depth, masks, track2d, kp0, _ = _scene()
    bare = Track2D(rollout=0, uv=track2d.uv, visible=track2d.visible, fb_error=track2d.fb_error, backend="test")
    assert fit_rigid_motions(bare, depth, depth[0], masks, cam) is None
    t3 = lift(bare, depth, _fit(), cam)
    out = lift_rigid(t3, bare, depth, depth[0], masks, kp0, np.full(4, ID), cam, complete_tracks)
    alone = complete_tracks(t3, bare, depth, np.full(4, ID), cam)
    np.testing.assert_array_equal(out.xyz, alone.xyz)
    np.testing.assert_array_equal(out.fill, alone.fill)


def test_a_keypoint_carried_while_covered_is_held_not_vanished_when_its_object_is_lost():
    # Frames 3..5: something nearer covers keypoint 0 while the fit carries it. From frame 6 no support
    # point is seen (the object is lost) and the pixels where the keypoints were show the far table.
    from pipeline.depth.completion import HELD, VANISHED

    cam, depth, masks, track2d, kp0, truth = _scene()
    depth = depth.copy()
    for t in (3, 4, 5):
        u, v = np.rint(track2d.uv[t, 0]).astype(int)
        depth[t, v - 2:v + 3, u - 2:u + 3] -= 0.05
    depth[6:] = 1.2
    sv = np.array(track2d.support_visible, copy=True)
    sv[6:] = False
    vis = np.array(track2d.visible, copy=True)
    vis[6:] = False
    lost = Track2D(rollout=0, uv=track2d.uv, visible=vis, fb_error=track2d.fb_error, backend="test",
                   support_uv=track2d.support_uv, support_visible=sv, support_instance=track2d.support_instance)
    out = _lift_rigid(cam, depth, masks, lost, kp0)
    assert (out.fill[3:6, 0] == OCCLUDED).all()
    assert (out.fill[6:, 0] == HELD).all()
    np.testing.assert_allclose(out.xyz[6:, 0], np.repeat(truth[5:6, 0], T - 6, axis=0), atol=1e-3)
    assert (out.fill[6:, 1:] == VANISHED).all()  # seen until the object went: the table shows through
