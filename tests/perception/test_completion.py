"""complete_tracks: covered (under a hand) versus vanished keypoints."""

from __future__ import annotations

import numpy as np

from pipeline.core.types import Camera, DepthFit, Track2D, Track3D
from pipeline.depth.completion import HELD, SEEN, VANISHED, complete_tracks


def test_keypoint_lost_under_an_occluder_is_not_called_vanished_when_carried_away():
    cam = Camera(K=np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]), T_world_cam=np.eye(4), width=320,
                 height=240)
    T = 3
    uv = np.array([[[160.0, 120.0], [60.0, 120.0]]] * T)
    p = np.array([[0.0, 0.0, 1.0], [(60 - 160) / 300.0, 0.0, 1.0]])
    xyz = np.full((T, 2, 3), np.nan)
    xyz[0] = p
    valid = np.zeros((T, 2), bool)
    valid[0] = True
    depth = np.full((T, 240, 320), 2.0, np.float32)  # the table far behind
    depth[1, 115:126, 155:166] = 0.5  # frame 1: a hand in front of keypoint 0 only
    fit = DepthFit(alpha=1.0, beta=0.0, residual_rmse=0.0, inlier_fraction=1.0,
                   residual_map=np.zeros((240, 320), np.float32), space="depth")
    tr3 = Track3D(rollout=0, xyz=xyz, valid=valid, depth_fit=fit, backend="test")
    tr2 = Track2D(rollout=0, uv=uv, visible=valid, fb_error=np.zeros((T, 2)), backend="test")
    out = complete_tracks(tr3, tr2, depth, np.array([1, 2]), cam)
    # Keypoint 0: covered at frame 1, the hand and it gone at frame 2: held, not vanished.
    assert out.fill[:, 0].tolist() == [SEEN, HELD, HELD]
    np.testing.assert_allclose(out.xyz[2, 0], p[0])
    # Keypoint 1: nothing in front, the camera sees through where it was: vanished.
    assert out.fill[:, 1].tolist() == [SEEN, VANISHED, VANISHED]
