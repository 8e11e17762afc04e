"""Rollouts from a folder of videos and depth from files: resampling in time and space, adjust_K."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.core.context import StageContext
from pipeline.core.types import Rollout
from pipeline.core.video import decode_mp4
from pipeline.depth.files import FileDepth
from pipeline.observation.files import SceneImportError
from pipeline.rollouts.folder import FolderVideos, probe_video
from pipeline.rollouts.frames import adjust_K, apply_plan, resample_plan
from tests.scene_import._scene import write_video


def test_37_frames_10fps_400x300_to_T_frames_320x240(scene, rollout_files):
    videos, _ = rollout_files
    info = probe_video(videos / "rollout_0.mp4")
    assert info["source_frames"] == 37 and info["source_fps"] == pytest.approx(10.0)
    assert info["source_size"] == [400, 300]
    fv = FolderVideos(videos)
    rs = fv.generate(scene.obs, n=16, t=24, seed=5, ctx=StageContext())
    assert fv.name == rs.backend == "folder:videos" and rs.count == 3 and rs.seed == 5
    rec = fv.last_resampling
    assert rec["n_requested"] == 16 and rec["n_found"] == 3 and rec["t"] == 24 and rec["size"] == [320, 240]
    want = np.floor(np.linspace(0, 36, 24) + 0.5).astype(int).tolist()
    for r, v in zip(rs.rollouts, rec["videos"]):
        assert r.frames.shape == (24, 240, 320, 3) and r.frames.dtype == np.uint8
        assert np.array_equal(r.frames, decode_mp4(r.video_mp4)), "frames are the decoded stored video"
        assert r.backend == "folder:videos"
        assert v["indices"] == want and v["source_frames"] == 37 and v["source_fps"] == pytest.approx(10.0)
        assert v["crop_box"] == [0, 0, 400, 300] and v["scale"] == pytest.approx([0.8, 0.8])
        assert r.fps == pytest.approx(10.0 * 23 / 36) == v["fps"], "same duration as the source clip"
    assert [v["file"] for v in rec["videos"]] == ["rollout_0.mp4", "rollout_1.mp4", "rollout_2.mp4"]
    # Frame 0 comes back onto the observation (same view): small codec/resize error only.
    err = np.abs(rs.rollouts[0].frames[0].astype(float) - scene.obs.rgb.astype(float)).mean()
    assert err < 6.0
    assert FolderVideos(videos).generate(scene.obs, n=2, t=8, seed=0, ctx=StageContext()).count == 2


def test_wider_video_is_centre_cropped_and_shorter_one_repeats_frames(scene, tmp_path):
    """A 16:9 clip made by padding the 4:3 frames: the centre crop gives the frames back."""
    folder = tmp_path / "wide"
    folder.mkdir()
    frames = np.stack([scene.obs.rgb] * 5)
    padded = np.pad(frames, ((0, 0), (0, 0), (53, 53), (0, 0)))  # 426x240
    write_video(folder / "r10.mp4", padded, 24.0)
    write_video(folder / "r2.avi", frames, 30.0, size=(160, 120))
    fv = FolderVideos(folder)
    rs = fv.generate(scene.obs, n=4, t=9, seed=0, ctx=StageContext())
    r2, r10 = fv.last_resampling["videos"]
    assert (r2["file"], r10["file"]) == ("r2.avi", "r10.mp4"), "natural sort order"
    assert r10["crop_box"] == [53, 0, 373, 240] and r10["scale"] == [1.0, 1.0]
    assert r10["indices"] == [0, 1, 1, 2, 2, 3, 3, 4, 4]
    assert r2["scale"] == [2.0, 2.0]
    got = rs.rollouts[1].frames[0]
    assert np.abs(got.astype(float) - scene.obs.rgb.astype(float)).mean() < 8.0  # mp4v loss only
    gray = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float64) for x in (got, scene.obs.rgb)]
    (dx, dy), _ = cv2.phaseCorrelate(*gray)
    assert abs(dx) < 0.3 and abs(dy) < 0.3, "the crop lands on the observation's pixels"


def test_empty_unreadable_and_missing_videos_are_named(scene, tmp_path):
    empty = tmp_path / "e"
    empty.mkdir()
    with pytest.raises(SceneImportError, match=r"e: rollouts: no video file"):
        FolderVideos(empty).probe()
    with pytest.raises(SceneImportError, match=r"nope: rollouts: no such folder"):
        FolderVideos(tmp_path / "nope").probe()
    (empty / "zero.mp4").write_bytes(b"")
    with pytest.raises(SceneImportError, match=r"zero\.mp4: video: an empty file"):
        FolderVideos(empty).probe()
    (empty / "zero.mp4").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(SceneImportError, match=r"zero\.mp4: video: .*(could not open|no decodable frame)"):
        FolderVideos(empty).probe()


def test_adjust_K_maps_projections_through_crop_and_resize():
    K = np.array([[600.0, 0.0, 330.0], [0.0, 610.0, 170.0], [0.0, 0.0, 1.0]])
    assert np.array_equal(adjust_K(K, (0, 0, 640, 360), 1.0), K)
    plan = resample_plan(1, (640, 360), 1, (320, 240))
    assert plan["crop_box"] == [80, 0, 560, 360]
    K2 = adjust_K(K, plan["crop_box"], plan["scale"])
    yy, xx = np.mgrid[0:360, 0:640].astype(np.float64)
    for X in ([0.02, -0.01, 1.0], [-0.15, 0.08, 0.9], [0.1, 0.05, 1.3]):
        uvw = K @ np.asarray(X)
        u, v = uvw[:2] / uvw[2]
        blob = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 4.0 ** 2))
        out = apply_plan(blob[None].astype(np.float32), plan)[0].astype(np.float64)
        oy, ox = np.mgrid[0:240, 0:320]
        cu, cv = (out * ox).sum() / out.sum(), (out * oy).sum() / out.sum()
        uvw2 = K2 @ np.asarray(X)
        np.testing.assert_allclose([cu, cv], uvw2[:2] / uvw2[2], atol=0.05)
    assert K2[0, 0] == pytest.approx(600 * 2 / 3) and K2[1, 1] == pytest.approx(610 * 2 / 3)


def _rollout(index, t=24, h=240, w=320):
    return Rollout(index=index, frames=np.zeros((t, h, w, 3), np.uint8), fps=10.0, backend="test")


def test_file_depth_npy_stacks_follow_the_video_resampling(scene, rollout_files):
    videos, depth = rollout_files
    fd = FileDepth(depth, order=["rollout_0", "rollout_1", "rollout_2"])
    assert fd.name == "files:video_depth"
    d = fd.estimate(_rollout(1), StageContext())
    assert d.shape == (24, 240, 320) and d.dtype == np.float32
    src = np.load(depth / "rollout_1.npy")
    plan = fd.last_plans[1]
    assert plan["indices"] == np.floor(np.linspace(0, 36, 24) + 0.5).astype(int).tolist()
    assert plan["crop_box"] == [0, 0, 400, 300]
    # Frame 0 of the rollout's depth is the observation's depth (nearest-neighbour resize of an upscale).
    close = np.abs(d[0] - scene.obs.depth) < 0.005
    assert close.mean() > 0.95
    assert np.all(np.isin(d[-1], src[36]))


def test_file_depth_per_frame_png_and_npy_folders(tmp_path):
    base = np.linspace(0.5, 1.0, 40 * 60, dtype=np.float32).reshape(40, 60)
    for name, ext in (("a", ".png"), ("b", ".npy")):
        f = tmp_path / "dep" / name
        f.mkdir(parents=True)
        for k in range(12):
            d = base + 0.01 * k
            if ext == ".png":
                cv2.imwrite(str(f / f"{k}.png"), np.round(d * 1000).astype(np.uint16))
            else:
                np.save(f / f"{k}.npy", d)
    fd = FileDepth(tmp_path / "dep")
    a = fd.estimate(_rollout(0, t=4, h=40, w=60), StageContext())
    b = fd.estimate(_rollout(1, t=4, h=40, w=60), StageContext())
    assert fd.last_plans[0]["indices"] == [0, 4, 7, 11] and fd.last_plans[1]["entry"] == "b"
    np.testing.assert_allclose(a, b, atol=0.0006)  # png in mm, npy in metres
    np.testing.assert_allclose(b[3], base + 0.11, atol=1e-6)
    with pytest.raises(SceneImportError, match=r"dep: rollout depth: rollout 2: only 2 entries"):
        fd.estimate(_rollout(2), StageContext())
    with pytest.raises(SceneImportError, match=r"no entry named 'c'"):
        FileDepth(tmp_path / "dep", order=["a", "c"]).estimate(_rollout(1), StageContext())
