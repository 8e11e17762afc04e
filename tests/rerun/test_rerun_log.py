"""Write a real recording.rrd with every log function and read it back with rr.chunk.RrdReader."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr

from emboalign_viz import rerun_log as rl
from pipeline.core import types as t
from pipeline.core.video import decode_mp4, encode_mp4
from tests.store import synthetic as S

COSTS = ("above", "bad")


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "recording.rrd"
    rec = rl.open_recording(path, "20261214-221530-stack-s0-abcd")
    rl.log_observation(rec, S.observation())
    rl.log_keypoints(rec, S.keypoints())
    rl.log_rollouts(rec, S.rollout_set(3), S.plausibility(3))
    rl.log_tracks(rec, S.track2d(0), S.track3d(0))
    rl.log_tracks(rec, S.track2d(2), None)
    rl.log_costs(rec, S.rollout_cost(0), COSTS)
    rl.log_selection(rec, S.selection())
    rl.log_grasp(rec, S.grasp())
    rl.log_trajectory(rec, "xi0", S.trajectory())
    rl.log_trajectory(rec, "xi_opt", S.trajectory("optimized", offset=0.01))
    rl.log_opt_trace(rec, S.opt_trace())
    rl.log_verdict(rec, S.verdict())
    rl.select_rollout(rec, 2)
    rl.close_recording(rec)
    reader = rr.chunk.RrdReader(str(path))
    return path, reader, reader.stream().collect()


@pytest.fixture(scope="module")
def chunks(rrd):
    path, _, _ = rrd
    return list(rr.chunk.RrdReader(str(path)).stream())


def _column(chunks, entity, column):
    """Rows of one component column of one entity, across its chunks (static ones included)."""
    rows = []
    for chunk in chunks:
        if chunk.entity_path == entity:
            rb = chunk.to_record_batch()
            name = next((n for n in rb.schema.names if n.endswith(column)), None)
            if name is not None:
                rows.extend(rb.column(name).to_pylist())
    if not rows:
        raise KeyError(f"{entity} has no column {column}")
    return rows


def test_recording_identity_and_blueprint(rrd):
    _, reader, _ = rrd
    (entry,) = reader.recordings()
    assert (entry.application_id, entry.recording_id) == ("emboalign_viz", "20261214-221530-stack-s0-abcd")
    assert len(reader.blueprints()) >= 1


def test_observation_camera_and_cloud(chunks):
    obs = S.observation()
    assert np.allclose(np.array(_column(chunks, rl.CAMERA, "translation")[0]), obs.camera.T_world_cam[:3, 3])
    K = np.array(_column(chunks, rl.CAMERA, "image_from_camera")[0]).reshape(3, 3).T  # column-major
    assert np.allclose(K, obs.camera.K)
    assert _column(chunks, rl.CAMERA_RGB, "media_type")[0] == ["image/png"]
    assert _column(chunks, rl.CAMERA_DEPTH, "meter")[0] == [1.0]
    cloud = np.array(_column(chunks, rl.CLOUD, "positions")[0])
    assert cloud.shape == (S.H * S.W - 1, 3)  # every valid pixel (one has depth 0)
    assert np.allclose(cloud[:, 2], 0.9 - obs.depth.reshape(-1)[1:], atol=1e-6)  # camera looks straight down


def test_cloud_is_subsampled():
    depth = np.ones((300, 400), np.float32)
    pts, idx = rl.backproject_depth(depth, t.Camera(np.array([[100.0, 0, 200], [0, 100, 150], [0, 0, 1]]),
                                                    np.eye(4), 400, 300))
    assert len(pts) == rl.MAX_CLOUD_POINTS and len(np.unique(idx)) == rl.MAX_CLOUD_POINTS


def test_keypoints_3d_and_2d(chunks):
    kps = S.keypoints()
    assert np.allclose(np.array(_column(chunks, rl.KEYPOINTS, "positions")[0]), kps.xyz)
    assert _column(chunks, rl.KEYPOINTS, "labels")[0] == ["0", "1", "2", "3"]
    assert np.allclose(np.array(_column(chunks, rl.CAMERA_KEYPOINTS, "positions")[0]), kps.uv)


def test_rollout_frames_are_jpeg_per_frame(rrd):
    _, _, store = rrd
    df = store.reader(index=rl.FRAME, contents="/rollouts/**").to_pandas()
    for i in range(3):
        blobs = [b for b in df[f"{rl.rollout_path(i)}/frames:EncodedImage:blob"] if b is not None]
        assert len(blobs) == S.T_FRAMES
        first = bytes(np.asarray(blobs[0][0], dtype=np.uint8))
        assert first[:2] == b"\xff\xd8"  # JPEG, not raw pixels
        assert len(first) < S.H * S.W * 3
    assert f"{rl.rollout_path(0)}/frames:Image:buffer" not in df.columns


def test_scores_costs_and_tracks(rrd, chunks):
    _, _, store = rrd
    plaus, cost = S.plausibility(3), S.rollout_cost(0)
    assert [v[0] for v in (_column(chunks, f"{rl.rollout_path(i)}/s_vis", "scalars")[0] for i in range(3))] \
        == pytest.approx(list(plaus.s_vis))
    df = store.reader(index=rl.FRAME, contents="/rollouts/00/**").to_pandas().sort_values(rl.FRAME)
    for c, name in enumerate(COSTS):
        series = np.array([v[0] for v in df[f"/rollouts/00/cost/{name}:Scalars:scalars"]])
        assert np.array_equal(series, cost.values[:, c], equal_nan=True)
    tr2 = S.track2d(0)
    per_frame = list(df["/rollouts/00/tracks2d:Points2D:positions"])
    assert [len(p) for p in per_frame] == list(tr2.visible.sum(1))
    assert np.allclose(np.stack(per_frame[3]), tr2.uv[3][tr2.visible[3]])
    lifted = list(df["/rollouts/00/keypoints3d:Points3D:positions"])
    assert np.allclose(np.stack(lifted[5]), S.track3d(0).xyz[5])
    assert len(_column(chunks, "/rollouts/02/tracks2d", "positions")) == S.T_FRAMES


def test_selection_grasp_trajectory_optimizer_verdict(rrd, chunks):
    _, _, store = rrd
    table = _column(chunks, rl.SELECTION, "text")[0][0]
    assert "| 1 | 2 |" in table and "accepted" in table and "eps = 0.002" in table
    assert _column(chunks, "/rollouts/00/status", "text")[0][0].startswith("rejected")
    log = [v[0] for v in _column(chunks, rl.DECISIONS, "text")]
    assert any("rollout 2" in line and "accepted" in line for line in log) and any("verdict" in line for line in log)
    g = S.grasp()
    assert np.allclose(_column(chunks, rl.GRASP, "translation")[0], g.T_world_grasp[:3, 3])
    assert np.allclose(np.array(_column(chunks, f"{rl.GRASP}/contacts", "positions")[0]),
                       g.contacts - g.T_world_grasp[:3, 3])
    assert len(_column(chunks, f"{rl.GRASP}/gripper", "centers")[0]) == 3
    xi0 = S.trajectory()
    strip = np.array(_column(chunks, f"{rl.TRAJECTORY}/xi0", "strips")[0][0])
    assert np.allclose(strip, xi0.T_world_ee[:, :3, 3])
    ee = _column(chunks, f"{rl.TRAJECTORY}/xi_opt/ee", "translation")
    assert len(ee) == S.T_FRAMES and np.allclose(ee[0], xi0.T_world_ee[0, :3, 3] + [0.01, 0, 0])
    trace = S.opt_trace()
    df = store.reader(index=rl.ITERATION, contents="/optimizer/**").to_pandas().sort_values(rl.ITERATION)
    assert [v[0] for v in df["/optimizer/objective:Scalars:scalars"]] == pytest.approx(list(trace.objective))
    assert [v[0] for v in df["/optimizer/cost/above:Scalars:scalars"]] == pytest.approx(list(trace.constraint_costs[:, 0]))
    iterate = _column(chunks, rl.TRAJECTORY_ITERATE, "strips")
    assert len(iterate) == len(trace.objective)
    assert np.allclose(np.array(iterate[-1][0]), trace.iterates[-1, :, :3])
    assert "SUCCESS (kinematic-sim)" in _column(chunks, rl.VERDICT, "text")[0][0]


def test_rrd_size_of_a_full_rollout_set_stays_small(tmp_path):
    """16 rollouts x 48 frames at 320x240 as JPEG: a few MB, far below the 177 MB of raw pixels."""
    rollouts = []
    for i in range(16):
        data = encode_mp4(S.textured_frames(48, 240, 320, seed=i), 12.0)
        rollouts.append(t.Rollout(i, decode_mp4(data), 12.0, "test", data))
    path = tmp_path / "recording.rrd"
    rec = rl.open_recording(path, "size-check")
    rl.log_rollouts(rec, t.RolloutSet(tuple(rollouts), "test", 0))
    rl.close_recording(rec)
    size = path.stat().st_size
    raw = 16 * 48 * 240 * 320 * 3
    assert size < 40e6 and size < raw / 10, f"{size / 1e6:.1f} MB"
