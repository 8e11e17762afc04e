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


CENTRE = np.array([0.3, -0.66, 0.15])  # in the middle of the image, 0.9 m from the camera


def _motion(t: int) -> tuple[np.ndarray, np.ndarray]:
    """The box's rotation and offset at frame t (about CENTRE)."""
    return _rot("z", 0.03 * t) @ _rot("x", 0.05 * t), np.array([0.004, 0.002, 0.003]) * t


def _scene(seed: int = 0, noise: float = 0.0, scale_per_frame: float = 0.0):
    """A box's top face turning, tilting and moving: support points, keypoints, depth."""
    cam = S.camera()
    rng = np.random.default_rng(seed)
    centre = CENTRE
    sup0 = centre + np.column_stack([rng.uniform(-0.04, 0.04, 40), rng.uniform(-0.04, 0.04, 40), np.zeros(40)])
    kp0 = centre + np.array([[-0.03, -0.03, 0], [0.03, -0.025, 0], [0.0, 0.035, 0], [0.01, 0.0, 0]])
    sup, kps = [], []
    for t in range(T):
        R, off = _motion(t)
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


def _camera_motions(cam, range_error_m: float = 0.0) -> np.ndarray:
    """(T, 1, 4, 4) the box's motion in the camera frame, as a tracker reports it; its range along
    the viewing ray of the box's centre off by `range_error_m` from frame 1 on."""
    T_wc = np.asarray(cam.T_world_cam, dtype=np.float64)
    T_cw = np.linalg.inv(T_wc)
    out = np.zeros((T, 1, 4, 4))
    for t in range(T):
        R, off = _motion(t)
        Tw = np.eye(4)
        Tw[:3, :3], Tw[:3, 3] = R, CENTRE + off - R @ CENTRE
        Mc = T_cw @ Tw @ T_wc
        if t:
            c = T_cw[:3, :3] @ (CENTRE + off) + T_cw[:3, 3]
            Mc[:3, 3] += range_error_m * c / np.linalg.norm(c)
        out[t, 0] = Mc
    return out


def _with_motion(track2d: Track2D, motion: np.ndarray, support_visible=None) -> Track2D:
    return Track2D(rollout=0, uv=track2d.uv, visible=track2d.visible, fb_error=track2d.fb_error, backend="test",
                   support_uv=track2d.support_uv,
                   support_visible=track2d.support_visible if support_visible is None else support_visible,
                   support_instance=track2d.support_instance, support_motion=motion.astype(np.float32))


def test_the_trackers_motion_is_carried_with_its_range_corrected_by_the_video_depth():
    cam, depth, masks, track2d, kp0, truth = _scene()
    wrong = _with_motion(track2d, _camera_motions(cam, range_error_m=0.03))
    T_cw = np.linalg.inv(cam.T_world_cam)
    M = _camera_motions(cam, range_error_m=0.03)[:, 0]
    kp_c = kp0 @ T_cw[:3, :3].T + T_cw[:3, 3]
    uncorrected = np.einsum("tij,kj->tki", M[:, :3, :3], kp_c) + M[:, None, :3, 3]
    truth_c = truth @ T_cw[:3, :3].T + T_cw[:3, 3]
    assert np.linalg.norm(uncorrected - truth_c, axis=2)[1:].min() > 0.025  # the tracker's range is 3 cm off
    out = _lift_rigid(cam, depth, masks, wrong, kp0)
    err = np.linalg.norm(out.xyz - truth, axis=2)
    assert err.max() < 3e-3, err.max()  # the support points' depth puts it back
    # Where half the support points are covered by something 5 cm nearer (a gripper over the box),
    # the range comes from the farthest cluster of the seen ones, not from their median.
    covered = depth.copy()
    for t in range(1, T):
        for u, v in np.rint(track2d.support_uv[t, :20]).astype(int):
            covered[t, v - 1:v + 2, u - 1:u + 2] = depth[t, v - 1:v + 2, u - 1:u + 2] - 0.05
    out = _lift_rigid(cam, covered, masks, wrong, kp0)
    assert np.linalg.norm(out.xyz - truth, axis=2)[:, :3].max() < 3e-3


def test_the_trackers_motion_carries_an_object_whose_support_is_lost_in_depth():
    # Frames 6..: only 3 support points are seen (fewer than a 3D fit needs): the tracker's motion
    # (exact here) still carries every keypoint.
    cam, depth, masks, track2d, kp0, truth = _scene()
    sv = np.array(track2d.support_visible, copy=True)
    sv[6:, 3:] = False
    fits = fit_rigid_motions(_with_motion(track2d, _camera_motions(cam), sv), depth, depth[0], masks, cam)
    assert fits.ok.all()
    out = _lift_rigid(cam, depth, masks, _with_motion(track2d, _camera_motions(cam), sv), kp0)
    assert np.linalg.norm(out.xyz - truth, axis=2).max() < 1e-3
    # Without the tracker's motion there is no fit from frame 6 on.
    none = np.full((T, 1, 4, 4), np.nan)
    assert not fit_rigid_motions(_with_motion(track2d, none, sv), depth, depth[0], masks, cam).ok[6:].any()


def test_the_range_offset_is_the_objects_own_cluster():
    from pipeline.depth.rigid import RigidLiftConfig, _range_offset

    cfg = RigidLiftConfig()
    rng = np.random.default_rng(4)
    # Depth noise alone over a still object the tracker holds exactly does not move it.
    offsets = [_range_offset(rng.normal(0.0, 0.003, 40), cfg)[0] for _ in range(200)]
    assert abs(np.mean(offsets)) < 0.0005 and np.abs(offsets).max() < 0.002
    # The table behind the object's blurred edges (30 % of the points, 2.5 cm farther) does not
    # push a still object into the table.
    dz = np.concatenate([rng.normal(0.0, 0.002, 28), rng.normal(0.025, 0.002, 12)])
    shift, frac = _range_offset(dz, cfg)
    assert abs(shift) < 0.0015 and 0.65 <= frac <= 0.75, (shift, frac)
    # An occluder 5 cm nearer over 60 % of the points: the object's own 40 % fix its range 1 cm back.
    dz = np.concatenate([rng.normal(-0.05, 0.003, 24), rng.normal(0.01, 0.003, 16)])
    shift, frac = _range_offset(dz, cfg)
    assert abs(shift - 0.01) < 0.0025 and 0.35 <= frac <= 0.45, (shift, frac)
    # The tracker's range 4 cm off, every point agreeing: corrected by all of it.
    shift, frac = _range_offset(rng.normal(-0.04, 0.002, 30), cfg)
    assert abs(shift + 0.04) < 0.001 and frac == 1.0
    assert np.isnan(_range_offset(np.linspace(-0.2, 0.2, 12), cfg)[0])  # no cluster: no correction
