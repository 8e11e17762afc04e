"""The CoTracker3 adapter: stand-ins with the hub model's call signature, loading from a local checkout,
the message when it is absent, and the real model when EMBOALIGN_COTRACKER_REPO points at one."""

from __future__ import annotations

import logging
import os
import textwrap
from dataclasses import replace

import numpy as np
import pytest
import torch

import pipeline.tracking.cotracker3 as ct
from pipeline.core.context import StageContext
from pipeline.core.types import Rollout
from pipeline.tracking.cotracker3 import CoTracker3, CoTrackerConfig, CoTrackerUnavailable, support_points

T, H, W = 12, 48, 64
FLOW = np.array([1.5, -0.5])  # pixels per frame
QUERY = np.array([[10.0, 20.0], [30.0, 24.0], [40.0, 30.0]])


class FlowModel:
    """Offline hub signature: every query moves by FLOW per frame; query 1 is hidden from frame 6 on."""

    def __init__(self, float_visibility: bool = False):
        self.calls: list[dict] = []
        self.float_visibility = float_visibility

    def __call__(self, video, queries=None, segm_mask=None, grid_size=0, grid_query_frame=0, backward_tracking=False):
        self.calls.append({"video": video, "queries": queries})
        B, n_t = video.shape[:2]
        N = queries.shape[1]
        t = torch.arange(n_t, dtype=torch.float32)[None, :, None, None]
        tracks = queries[:, None, :, 1:] + t * torch.tensor(FLOW, dtype=torch.float32)
        vis = torch.ones((B, n_t, N), dtype=torch.bool)
        vis[:, 6:, 1] = False
        if self.float_visibility:
            return tracks, vis.float() * 0.8 + 0.1  # 0.9 visible, 0.1 hidden
        return tracks, vis


class OnlineFlowModel:
    """Online hub signature: registers queries on the first step, then returns every frame seen so far."""

    step = 8

    def __init__(self):
        self.queries = None
        self.seen = 0
        self.chunks: list[int] = []

    def __call__(self, video_chunk, is_first_step=False, queries=None, grid_size=5, grid_query_frame=0,
                 add_support_grid=False):
        if is_first_step:
            self.queries, self.seen = queries, 0
            return None, None
        assert video_chunk.shape[1] == 2 * self.step
        self.chunks.append(video_chunk.shape[1])
        self.seen = 2 * self.step if self.seen == 0 else self.seen + self.step
        t = torch.arange(self.seen, dtype=torch.float32)[None, :, None, None]
        tracks = self.queries[:, None, :, 1:] + t * torch.tensor(FLOW, dtype=torch.float32)
        return tracks, torch.ones(tracks.shape[:3], dtype=torch.bool)


def rollout(n_frames: int = T) -> Rollout:
    rng = np.random.default_rng(0)
    return Rollout(index=2, frames=rng.integers(0, 255, size=(n_frames, H, W, 3), dtype=np.uint8), fps=8.0,
                   backend="test")


def masks() -> np.ndarray:
    m = np.zeros((H, W), np.int32)
    m[10:30, 5:25] = 1
    m[20:40, 40:60] = 2
    return m


def test_tracks_follow_the_known_motion_and_support_points_are_dropped():
    model = FlowModel()
    tracker = CoTracker3(CoTrackerConfig(grid_size=10), model=model)
    assert tracker.name == "cotracker3:offline" and "CC BY-NC 4.0" in tracker.note
    r = rollout()
    tr = tracker.track(r, QUERY, StageContext(), support_mask=masks())
    assert tr.backend == "cotracker3:offline" and tr.rollout == 2
    assert tr.uv.shape == (T, 3, 2) and tr.visible.shape == (T, 3) and tr.fb_error.shape == (T, 3)
    truth = QUERY[None] + np.arange(T)[:, None, None] * FLOW
    np.testing.assert_allclose(tr.uv, truth, atol=1e-4)
    assert tr.visible[:, [0, 2]].all()
    assert tr.visible[:6, 1].all() and not tr.visible[6:, 1].any()
    assert np.all(tr.fb_error[0] == 0) and np.isnan(tr.fb_error[1:]).all()

    (call,) = model.calls
    video, q = call["video"], call["queries"]
    assert tuple(video.shape) == (1, T, 3, H, W) and video.dtype == torch.float32
    np.testing.assert_array_equal(video[0].permute(0, 2, 3, 1).numpy(), r.frames.astype(np.float32))  # 0..255
    sup = support_points(masks(), 10)
    assert len(sup) > 0 and q.shape == (1, 3 + len(sup), 3)
    assert torch.all(q[0, :, 0] == 0)  # every query at t = 0
    np.testing.assert_allclose(q[0, :3, 1:].numpy(), QUERY)
    on = masks()[np.rint(q[0, 3:, 2].numpy()).astype(int), np.rint(q[0, 3:, 1].numpy()).astype(int)]
    assert (on > 0).all()  # support points lie on the instances, like CoTracker's segm_mask grid
    assert {1, 2} <= set(on.tolist())


def test_without_support_mask_only_the_queries_are_sent():
    model = FlowModel()
    CoTracker3(CoTrackerConfig(), model=model).track(rollout(), QUERY, StageContext())
    assert model.calls[0]["queries"].shape == (1, 3, 3)


def test_float_visibility_is_thresholded_and_leaving_the_image_hides_a_point():
    q = np.array([[60.0, 20.0], [30.0, 24.0]])  # point 0 leaves the right border after 2-3 frames
    tr = CoTracker3(CoTrackerConfig(), model=FlowModel(float_visibility=True)).track(rollout(), q, StageContext())
    assert tr.visible.dtype == bool
    assert tr.visible[:3, 0].all() and not tr.visible[3:, 0].any()  # 60 + 1.5 t > 63 from t = 3
    assert tr.visible[:6, 1].all() and not tr.visible[6:, 1].any()


def test_online_variant_pads_short_videos_and_crops_back():
    model = OnlineFlowModel()
    tracker = CoTracker3(CoTrackerConfig(variant="online"), model=model)
    assert tracker.name == "cotracker3:online"
    tr = tracker.track(rollout(12), QUERY, StageContext())
    assert tr.uv.shape == (12, 3, 2) and tr.visible.all()
    np.testing.assert_allclose(tr.uv, QUERY[None] + np.arange(12)[:, None, None] * FLOW, atol=1e-4)
    assert model.chunks == [16]
    model2 = OnlineFlowModel()
    tr = CoTracker3(CoTrackerConfig(variant="online"), model=model2).track(rollout(30), QUERY, StageContext())
    assert tr.uv.shape == (30, 3, 2) and len(model2.chunks) == 3  # padded to 32 frames: windows at 0, 8, 16


def test_bad_model_output_shape_is_reported():
    def wrong(video, queries=None, **kw):
        return torch.zeros(1, video.shape[1], 2), torch.zeros(1, video.shape[1], 2, dtype=torch.bool)

    with pytest.raises(ValueError, match=r"tracks of shape .* expected \(1, 12, 3, 2\)"):
        CoTracker3(CoTrackerConfig(), model=wrong).track(rollout(), QUERY, StageContext())


def test_missing_checkout_says_how_to_obtain_it(tmp_path, monkeypatch):
    monkeypatch.setattr(ct, "_hub_dir", lambda: tmp_path / "hub")
    with pytest.raises(CoTrackerUnavailable) as e:
        CoTracker3(CoTrackerConfig(repo_dir=str(tmp_path / "nowhere")))
    msg = str(e.value)
    for needle in ("no co-tracker checkout", "git clone https://github.com/facebookresearch/co-tracker",
                   "huggingface.co/facebook/cotracker3/resolve/main/scaled_offline.pth", "--cotracker-repo",
                   "EMBOALIGN_COTRACKER_REPO", "CC BY-NC 4.0"):
        assert needle in msg, needle
    with pytest.raises(CoTrackerUnavailable, match="torch hub dir .*no repo_dir and no EMBOALIGN_COTRACKER_REPO"):
        CoTracker3(CoTrackerConfig())
    repo = tmp_path / "co-tracker"
    repo.mkdir()
    (repo / "hubconf.py").write_text("")
    with pytest.raises(CoTrackerUnavailable, match=r"no scaled_offline\.pth in .*co-tracker/checkpoints"):
        CoTracker3(CoTrackerConfig(repo_dir=str(repo)))
    env = {"EMBOALIGN_COTRACKER_REPO": str(repo), "EMBOALIGN_COTRACKER_CHECKPOINT": "/x/y.pth"}
    cfg = CoTrackerConfig.from_env(environ=env)
    assert cfg.repo_dir == str(repo) and cfg.checkpoint == "/x/y.pth"
    assert CoTrackerConfig.from_env(repo_dir="/flag", environ=env).repo_dir == "/flag"


FAKE_HUBCONF = '''
import torch


class _Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.shift = torch.nn.Parameter(torch.zeros(2))


class _Predictor(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.model = _Net()

    def forward(self, video, queries=None, segm_mask=None, grid_size=0, grid_query_frame=0, backward_tracking=False):
        B, T = video.shape[:2]
        N = queries.shape[1]
        tracks = queries[:, None, :, 1:].expand(B, T, N, 2) + self.model.shift
        return tracks, torch.ones(B, T, N, dtype=torch.bool)


def cotracker3_offline(*, pretrained=True, **kwargs):
    assert not pretrained, "the adapter must not ask the hub to download weights"
    return _Predictor()
'''


def test_loads_a_local_checkout_through_torch_hub_and_its_checkpoint(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(ct, "_hub_dir", lambda: tmp_path / "hub")
    monkeypatch.setattr(ct, "_licence_logged", False)
    hub = tmp_path / "hub"
    repo = hub / ct.HUB_REPO_DIRNAME  # laid out as torch hub caches it
    repo.mkdir(parents=True)
    (repo / "hubconf.py").write_text(textwrap.dedent(FAKE_HUBCONF))
    # No checkpoint: refused unless random weights are asked for, which the name then says.
    with caplog.at_level(logging.INFO, logger="pipeline.tracking.cotracker3"):
        tr = CoTracker3(CoTrackerConfig(repo_dir=str(hub), random_weights=True))
    assert tr.name == "cotracker3:offline:random-weights" and tr.checkpoint is None
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "CC BY-NC 4.0" in warnings[0].getMessage()
    (hub / "checkpoints").mkdir()
    torch.save({"shift": torch.tensor([2.0, -1.0])}, hub / "checkpoints" / "scaled_offline.pth")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="pipeline.tracking.cotracker3"):
        tr = CoTracker3(CoTrackerConfig(repo_dir=str(hub)))
    assert not caplog.records  # the licence line is logged once per process
    assert tr.name == "cotracker3:offline" and tr.checkpoint == hub / "checkpoints" / "scaled_offline.pth"
    out = tr.track(rollout(), QUERY, StageContext())
    np.testing.assert_allclose(out.uv[1:], np.broadcast_to(QUERY + [2.0, -1.0], (T - 1, 3, 2)), atol=1e-5)
    np.testing.assert_allclose(out.uv[0], QUERY)


def test_in_the_stage_graph_on_the_embedded_tabletop():
    from pipeline.core.config import PipelineConfig
    from pipeline.graph.trial import Trial

    model = FlowModel()
    trial = Trial(PipelineConfig(task="stack", seed=0, n_rollouts=2, n_frames=12))
    try:
        trial.backends.tracker = CoTracker3(CoTrackerConfig(), model=model)
        trial.run_stage("plausibility")  # tracking follows the s_vis order
        rec = trial.run_stage("tracking")
        assert rec.state == "done", rec
        assert rec.backend == "cotracker3:offline" and rec.params["backend"] == "cotracker3:offline"
        (tr,) = trial.outputs["tracking"].tracks
        kp = trial.outputs["keypoints"]
        assert tr.uv.shape == (12, kp.count, 2) and tr.backend == "cotracker3:offline"
        assert model.calls[0]["queries"].shape[1] > kp.count  # support points from the instance masks
    finally:
        trial.close()


REAL_REPO = os.environ.get("EMBOALIGN_COTRACKER_REPO")


@pytest.mark.skipif(not REAL_REPO, reason="EMBOALIGN_COTRACKER_REPO is not set (no local CoTracker3 checkout)")
def test_real_cotracker3_tracks_a_moving_square():
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    cfg = replace(CoTrackerConfig.from_env(device=dev, license_ack=True), random_weights=True)
    tracker = CoTracker3(cfg)
    n, h, w = 16, 240, 320
    rng = np.random.default_rng(0)
    bg = rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)
    tex = rng.integers(0, 255, size=(60, 60, 3), dtype=np.uint8)
    frames = np.repeat(bg[None], n, axis=0)
    for t in range(n):
        x, y = 100 + 3 * t, 80 + t
        frames[t, y:y + 60, x:x + 60] = tex
    q = np.array([[120.0, 100.0], [140.0, 120.0], [150.0, 95.0]])
    m = np.zeros((h, w), np.int32)
    m[80:140, 100:160] = 1
    tr = tracker.track(Rollout(index=0, frames=frames, fps=8.0, backend="test"), q, StageContext(), support_mask=m)
    assert tr.uv.shape == (n, 3, 2) and tr.visible.shape == (n, 3)
    assert np.isfinite(tr.uv).all()
    if tracker.checkpoint is not None:  # real weights: the square's motion is recovered
        truth = q[None] + np.arange(n)[:, None, None] * np.array([3.0, 1.0])
        assert np.median(np.linalg.norm(tr.uv - truth, axis=2)) < 2.0
        assert tr.visible.mean() > 0.9
