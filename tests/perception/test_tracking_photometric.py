"""The rigid tracker's dense check: an object's own frame-0 pixels under a pose hypothesis."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.tracking.photometric import check_pose, object_model, project_points
from pipeline.tracking.rigid import RigidSupportConfig, RigidSupportTracker
from tests.perception import _synth as S

CENTRE = (150.0, 120.0)
HALF = 16.0
K = S.camera().K
ZERO = np.zeros(3)


def _table() -> np.ndarray:
    """(H, W, 3) float32: a wooden table, one colour family with grain (the check's assumption: what
    covers an object is not the colour of what it stands on)."""
    grain = S.texture(S.H, S.W, 11)
    return (np.array([150.0, 100.0, 60.0]) + 0.25 * (grain - grain.mean(axis=(0, 1)))).astype(np.float32)


def _scene(offset=(0.0, 0.0), occluder: bool = False):
    """Frame 0 and a frame t of a textured square on a table (depth 0.8 m, table 1 m)."""
    sq = S.Shape("square", CENTRE, HALF, 4)
    frames = np.zeros((2, S.H, S.W, 3), np.uint8)
    for t, off in enumerate([(0.0, 0.0), offset]):
        img = _table()
        sq.draw(img, np.asarray(off, dtype=np.float64))
        frames[t] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if occluder:  # a grey bar over the left half of the square where it stands at frame t
        x0 = int(CENTRE[0] + offset[0] - HALF - 3)
        frames[1, :, x0:x0 + int(HALF) + 3] = (128, 128, 132)
    mask = np.zeros((S.H, S.W), bool)
    c = np.rint(CENTRE).astype(int)
    mask[c[1] - int(HALF):c[1] + int(HALF) + 1, c[0] - int(HALF):c[0] + int(HALF) + 1] = True
    depth = np.where(mask, 0.8, 1.0).astype(np.float32)
    return frames, mask, depth


def _shift(px: tuple[float, float], z: float = 0.8) -> np.ndarray:
    """The camera-frame translation that moves a point at depth z by px pixels."""
    return np.array([px[0] * z / K[0, 0], px[1] * z / K[1, 1], 0.0])


def test_the_pose_that_explains_the_frame_matches_and_the_one_left_behind_reveals_the_table():
    frames, mask, depth = _scene(offset=(12.0, 5.0))
    model = object_model(frames[0].astype(np.float32), mask, depth, K, 500)
    assert model is not None and 200 <= model.X.shape[0] <= 500
    f0, f1 = frames[0].astype(np.float32), frames[1].astype(np.float32)
    assert check_pose(model, f0, ZERO, ZERO, K, 14.0).matched == 1.0
    assert check_pose(model, f0, ZERO, ZERO, K, 14.0, revealed=True).revealed == 0.0
    moved = _shift((12.0, 5.0))
    assert check_pose(model, f1, ZERO, moved, K, 14.0).matched > 0.97
    # At the place it left, the object's pixels show the table it stood on: more of them than the
    # tracker lets a kept pose show.
    assert check_pose(model, f1, ZERO, ZERO, K, 14.0).matched < 0.6
    assert check_pose(model, f1, ZERO, ZERO, K, 14.0, revealed=True).revealed > RigidSupportConfig().hold_max_revealed
    assert check_pose(model, f1, ZERO, moved, K, 14.0).cost < 0.25 * check_pose(model, f1, ZERO, ZERO, K, 14.0).cost
    # The pixels land where the projection says.
    uv = project_points(model.X, ZERO, moved, K)
    uv0 = project_points(model.X, ZERO, ZERO, K)
    np.testing.assert_allclose(uv - uv0, np.broadcast_to([12.0, 5.0], uv.shape), atol=1e-9)


def test_an_occluder_over_a_still_object_is_not_the_table():
    frames, mask, depth = _scene(occluder=True)
    model = object_model(frames[0].astype(np.float32), mask, depth, K, 500)
    f1 = frames[1].astype(np.float32)
    m = check_pose(model, f1, ZERO, ZERO, K, 14.0).matched
    assert 0.3 < m < 0.7, m  # half of it covered
    assert check_pose(model, f1, ZERO, ZERO, K, 14.0, revealed=True).revealed < 0.05


def test_a_still_object_stays_still_while_an_occluder_drags_its_points():
    # A ribbed square that never moves; a grey bar with a bright edge sweeps down over its left
    # part and LK's points there follow the edge. The square's own pixels say it did not move.
    T = 24
    frames = np.repeat(np.clip(np.rint(_table()), 0, 255).astype(np.uint8)[None], T, axis=0)
    c = np.rint(CENTRE).astype(int)
    h = int(HALF)
    frames[:, c[1] - h:c[1] + h + 1, c[0] - h:c[0] + h + 1] = (40, 60, 170)
    frames[:, c[1] - h + 3:c[1] + h - 2:7, c[0] - h + 3:c[0] + h - 2] = (25, 40, 120)  # a few ribs to track
    for t in range(6, T):
        y1 = c[1] - h + 2 * (t - 5)
        frames[t, :y1, c[0] - h - 4:c[0] + 4] = (128, 128, 132)
        frames[t, max(y1 - 2, 0):y1, c[0] - h - 4:c[0] + 4] = (230, 230, 230)
    from pipeline.core.types import Observation, Rollout
    mask = np.zeros((S.H, S.W), np.int32)
    mask[c[1] - h:c[1] + h + 1, c[0] - h:c[0] + h + 1] = 1
    depth = np.where(mask == 1, 0.8, 1.0).astype(np.float32)
    obs = Observation(rgb=frames[0], depth=depth, camera=S.camera(), instruction="", instance_masks=mask,
                      instance_names={1: "square"}, backend="test:synthetic")
    q = np.array([[c[0] - h + 3.0, c[1] - h + 3.0], [c[0] + h - 3.0, c[1] + h - 3.0], [c[0] + 8.0, c[1] - 6.0]])
    rollout = Rollout(index=0, frames=frames, fps=8.0, backend="test")
    tr = RigidSupportTracker().track(rollout, q, None, support_mask=mask, observation=obs)
    motion = np.asarray(tr.support_motion, dtype=np.float64)
    assert motion.shape == (T, 1, 4, 4)
    fitted = np.isfinite(motion[:, 0]).all(axis=(1, 2))
    # Held while the bar covers up to 60 % of it (near the end its grey is within the colour
    # tolerance of the lightest grain of the table, so the check stops vouching for the still pose).
    assert fitted[:22].all(), np.flatnonzero(~fitted)
    np.testing.assert_allclose(motion[fitted, 0], np.broadcast_to(np.eye(4), (int(fitted.sum()), 4, 4)), atol=1e-6)
    # The keypoint the bar never reaches stays exactly where it is.
    assert np.abs(tr.uv[:, 1] - q[1]).max() < 0.5
    # Without the dense check the support points' fit follows the bar.
    off = RigidSupportTracker(RigidSupportConfig(photometric=None)).track(rollout, q, None, support_mask=mask,
                                                                         observation=obs)
    moved = np.nanmax(np.abs(np.asarray(off.support_motion, dtype=np.float64)[:, 0, :3, 3]))
    assert moved > 0.005, moved


def test_a_fit_the_object_cannot_have_made_is_refused():
    # A cube's faces map onto each other by a quarter turn: points sliding over a covered cube fit
    # one as well as no motion. And the range along the viewing ray is what PnP knows least.
    from pipeline.core.types import Observation
    from pipeline.tracking.rigid import _Fit

    frames, mask, depth = _scene()
    obs = Observation(rgb=frames[0], depth=depth, camera=S.camera(), instruction="",
                      instance_masks=mask.astype(np.int32), instance_names={1: "cube"}, backend="test:synthetic")
    uv0 = np.array([[CENTRE[0] + dx, CENTRE[1] + dy] for dx in (-8.0, 0.0, 8.0) for dy in (-8.0, 8.0)])
    cfg = RigidSupportConfig()
    fit = _Fit(cfg, frames[0], uv0, np.ones(len(uv0), int), obs, 50)
    hold = (np.zeros(3), np.zeros(3))

    def turned(deg, axis=(0.0, 0.0, 1.0)):
        # turned about the object's own centre (camera frame), so only the rotation changes
        c = np.nanmean(fit.X0, axis=0)
        rvec = np.radians(deg) * np.asarray(axis)
        R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        return rvec, c - R @ c

    for gap in (1, 3, 40):
        assert not fit._plausible_step(0, hold, turned(90.0), gap)
        assert not fit._plausible_step(0, hold, turned(-88.0, (1.0, 0.0, 0.0)), gap)
    assert fit._plausible_step(0, hold, turned(4.0), 1)
    assert fit._plausible_step(0, hold, turned(45.0), 2) and not fit._plausible_step(0, hold, turned(45.0), 1)
    c = np.nanmean(fit.X0, axis=0)
    ray = c / np.linalg.norm(c)
    assert fit._plausible_step(0, hold, (np.zeros(3), 0.04 * ray), 1)
    assert not fit._plausible_step(0, hold, (np.zeros(3), 0.3 * ray), 1)  # a PnP fit shrunk into what is seen
    assert not fit._plausible_step(0, hold, (np.zeros(3), 0.3 * ray), 40)  # never more than range_cap_m
    assert cfg.turn_cap_deg < 90.0 and cfg.range_cap_m < 0.3


def _carry_scene(carry: bool, T: int = 24, start: int = 8, step=(3.0, 1.0)):
    """A small yellow square on the table, covered from frame 3 by a textured grey gripper bigger than it.
    From `start` the gripper moves by `step` px per frame, with the square under it (`carry`) or
    without it (the square vanished under the gripper: the table shows where it stood)."""
    h, g = 7, 11  # half sides: the square, the gripper
    table = np.clip(np.rint(_table()), 0, 255).astype(np.uint8)
    grip = (60.0 + 0.4 * (S.texture(2 * g + 1, 2 * g + 1, 5).mean(axis=2) - 128.0)).clip(10, 120)  # dark, like its fingers
    block = (np.array([225.0, 195.0, 40.0]) + 0.3 * (S.texture(2 * h + 1, 2 * h + 1, 8) - 128.0)).clip(0, 255)
    c0 = np.array([150.0, 120.0])
    frames = np.repeat(table[None], T, axis=0)
    truth = np.zeros((T, 2))
    for t in range(T):
        k = max(0, t - start + 1)
        pos = c0 + k * np.asarray(step)
        truth[t] = pos if carry else c0
        sq = np.rint(truth[t]).astype(int)
        if carry or t < start:
            frames[t, sq[1] - h:sq[1] + h + 1, sq[0] - h:sq[0] + h + 1] = block.astype(np.uint8)
        if t >= 3:
            gp = np.rint(pos + np.array([-7.0, -7.0])).astype(int)  # covers all but a strip of the square
            frames[t, gp[1] - g:gp[1] + g + 1, gp[0] - g:gp[0] + g + 1] = grip[..., None].astype(np.uint8)
    mask = np.zeros((S.H, S.W), np.int32)
    c = np.rint(c0).astype(int)
    mask[c[1] - h:c[1] + h + 1, c[0] - h:c[0] + h + 1] = 1
    depth = np.where(mask == 1, 0.8, 1.0).astype(np.float32)
    return frames, mask, depth, truth


def _carried_track(frames, mask, depth, cfg=RigidSupportConfig(carry=True)):
    from pipeline.core.types import Observation, Rollout
    obs = Observation(rgb=frames[0], depth=depth, camera=S.camera(), instruction="", instance_masks=mask,
                      instance_names={1: "block"}, backend="test:synthetic")
    q = np.array([[150.0, 120.0]])
    rollout = Rollout(index=0, frames=frames, fps=8.0, backend="test")
    tr = RigidSupportTracker(cfg).track(rollout, q, None, support_mask=mask, observation=obs)
    return tr, np.asarray(tr.support_motion, dtype=np.float64)[:, 0]


def test_an_object_carried_off_under_its_gripper_moves_with_it():
    frames, mask, depth, truth = _carry_scene(carry=True)
    tr, motion = _carried_track(frames, mask, depth)
    fitted = np.isfinite(motion).all(axis=(1, 2))
    assert fitted.all(), np.flatnonzero(~fitted)
    # Where the motion puts the square's centre against where it is: within 2 px after 16 frames
    # and 48 px of travel, with a strip of the square showing.
    c = np.array([[0.0, 0.0, 0.8]]) + np.array([(150.0 - K[0, 2]) * 0.8 / K[0, 0], (120.0 - K[1, 2]) * 0.8 / K[1, 1], 0.0])
    placed = np.array([project_points(c, cv2.Rodrigues(m[:3, :3])[0], m[:3, 3], K)[0] for m in motion])
    err = np.linalg.norm(placed - truth, axis=1)
    assert err.max() < 2.0, np.round(err, 2)
    assert np.linalg.norm(tr.uv[-1, 0] - truth[-1]) < 2.5
    # Without the carrier (the default) the square is lost once it leaves its place: no motion there.
    _, off = _carried_track(frames, mask, depth, RigidSupportConfig())
    assert not np.isfinite(off[-8:]).all(axis=(1, 2)).any()


def test_an_object_that_vanished_under_a_moving_gripper_is_not_carried():
    frames, mask, depth, _ = _carry_scene(carry=False)
    _, motion = _carried_track(frames, mask, depth)
    # Where it stood the table shows: the gripper moving away did not take it along.
    fitted = np.isfinite(motion).all(axis=(1, 2))
    moved = np.abs(motion[fitted, :3, 3]).max()
    assert moved < 1e-6 or not fitted[-8:].any(), (moved, np.flatnonzero(fitted))
