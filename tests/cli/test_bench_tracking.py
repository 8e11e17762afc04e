"""`bench tracking` against the world's truth, and the `--seeds` / `--tasks` parsing of the bench commands."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from emboalign_viz.bench.tasks import ablation_markdown, seeds_text
from emboalign_viz.bench.tracking import (
    RolloutErrors,
    bench_tracking,
    format_bench_tracking,
    project_tracks,
    summarize,
    truth_visible,
)
from emboalign_viz.cli.bench import parse_seeds, parse_tasks
from emboalign_viz.cli.common import UsageError
from emboalign_viz.cli.main import main
from pipeline.core.config import TASKS, PipelineConfig
from pipeline.core.types import Camera
from pipeline.graph import Trial
from pipeline.graph.ablation import VARIANTS
from pipeline.sim import rendered_depth
from pipeline.sim._render import renderer_for
from pipeline.sim._truth import keypoint_tracks


def test_parse_seeds_ranges_and_lists():
    assert parse_seeds("100-101") == (100, 101)
    assert parse_seeds("3") == (3,)
    assert parse_seeds("5,2,9") == (5, 2, 9)
    assert parse_seeds("0-2, 10") == (0, 1, 2, 10)
    assert parse_seeds("7-7") == (7,)


@pytest.mark.parametrize("bad", ["", "a", "1-", "-3", "5-2", "1,,2", "1.5", "0-2,2"])
def test_parse_seeds_bad_input_is_a_usage_error(bad):
    with pytest.raises(UsageError, match="--seeds"):
        parse_seeds(bad)


def test_parse_tasks():
    assert parse_tasks("all") == TASKS
    assert parse_tasks("pour, stack") == ("pour", "stack")
    with pytest.raises(UsageError, match="nope"):
        parse_tasks("stack,nope")


def test_seeds_text_and_markdown_table_shape():
    assert seeds_text([100, 101, 102, 7, 9, 10]) == "100-102,7,9-10"
    tasks = ("stack", "pour")
    result = {"tasks": list(tasks), "trials": 2,
              "table": {v: {"stack": 1, "pour": 2} for v in VARIANTS},
              "average": {v: 75.0 for v in VARIANTS}}
    lines = ablation_markdown(result).splitlines()
    assert lines[0] == "| Variant | Stack | Pour | Avg. |"
    assert [ln.split(" | ")[0] for ln in lines[2:]] == ["| Constr.-only", "| Video-only", "| + Selection", "| + Opt"]
    assert lines[-1] == "| + Opt | 1/2 | 2/2 | 75.0% |"


def test_truth_visibility_rule():
    K = np.array([[100.0, 0, 5], [0, 100.0, 5], [0, 0, 1]])
    T = np.eye(4)  # camera at the origin looking down +z
    xyz = np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]])  # (1, 4, 3)
    uv, z = project_tracks(Camera(K=K, T_world_cam=T, width=10, height=10), xyz)
    assert np.allclose(uv[0, 0], [5, 5]) and np.allclose(z, 1.0)
    depth = np.full((1, 10, 10), 1.0, np.float32)
    depth[0, 5, 5] = 0.5  # something nearer covers the pixel of keypoints 0..2
    vis = truth_visible(uv, z, np.array([[True, False, True, True]]), depth)
    assert vis.tolist() == [[False, False, False, False]]  # covered; object hidden; covered; out of the image
    depth[0, 5, 5] = 1.005  # the keypoint's own surface (within tolerance)
    vis = truth_visible(uv, z, np.array([[True, False, True, True]]), depth)
    assert vis.tolist() == [[True, False, True, False]]


def test_summarize_pools_rollouts():
    def row(e2, e3, moving, rejected):
        return RolloutErrors(task="stack", seed=0, rollout=0, label="clean", err2d_px=np.array(e2, float),
                             err3d_m=np.array(e3, float), moving=np.array(moving), visible_fraction=0.5,
                             cost=0.1 if rejected else 0.0, rejected=rejected)

    d = summarize([row([1, 2, 3], [0.001, 0.002, np.nan], [False, True, True], True),
                   row([4, 5], [0.004, 0.005], [True, False], False)])
    assert d["rollouts"] == 2 and d["points"] == 5 and d["rejected_by_constraint"] == 1
    assert d["err2d_median_px"] == 3.0 and d["err2d_p95_px"] == pytest.approx(4.8)
    assert d["err3d_median_mm"] == pytest.approx(3.0) and d["nonfinite_3d"] == 1  # the nan is left out, counted
    assert d["moving"]["points"] == 3 and d["moving"]["err2d_median_px"] == 3.0
    assert d["rejected_fraction"] == 0.5 and d["visible_fraction"] == 0.5


def test_bench_tracking_small_run_cli(capsys):
    """One task, one seed, few rollouts and frames: every figure finite and sane, every label keyed."""
    assert main(["bench", "tracking", "--tasks", "stack", "--seeds", "100", "--n", "4", "--frames", "16",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["tasks"] == ["stack"] and out["seeds"] == [100]
    labels = out["per_task"]["stack"]
    assert "clean" in labels and set(labels) == set(out["per_label"])
    assert sum(d["rollouts"] for d in labels.values()) == 4  # every rollout counted once, under its label
    for label, d in labels.items():
        assert d["points"] > 0, label
        for key in ("err2d_median_px", "err2d_p95_px", "err3d_median_mm", "err3d_p95_mm"):
            assert math.isfinite(d[key]) and d[key] >= 0, (label, key)
        assert d["err2d_median_px"] <= d["err2d_p95_px"] and d["err3d_median_mm"] <= d["err3d_p95_mm"]
        assert 0 < d["visible_fraction"] <= 1
        assert 0 <= d["rejected_by_constraint"] <= d["rollouts"]
        assert 0 <= d["moving"]["points"] <= d["points"]
    clean = labels["clean"]
    # A tracker that follows the keypoints at all: clean, 16 frames, well under 20 px but not exact.
    assert 0 < clean["err2d_median_px"] < 20
    assert 0 < clean["err3d_median_mm"] < 50
    assert out["clean"]["rollouts"] == clean["rollouts"]
    assert sorted(r["rollout"] for r in out["per_rollout"]) == [0, 1, 2, 3]
    assert sum(r["points"] for r in out["per_rollout"] if r["label"] == "clean") == clean["points"]
    assert set(out["clean"]["meets_target"]) == set(out["clean"]["targets"])
    assert out["clean"]["rejected_fraction"] == clean["rejected_by_constraint"] / clean["rollouts"]


def test_bench_tracking_table_has_a_row_per_task_and_label():
    result = bench_tracking(tasks=("place-securely",), seeds=(101,), n_rollouts=3, n_frames=16, progress=lambda text: None)
    text = format_bench_tracking(result)
    for label in result["per_task"]["place-securely"]:
        assert any(line.startswith("place-securely") and label in line for line in text.splitlines())
    assert "seeds 101" in text and "clean rollouts against the targets" in text


def test_bench_cli_seed_errors(capsys):
    assert main(["bench", "tracking", "--seeds", "9-3"]) == 2
    assert "runs backwards" in capsys.readouterr().err
    assert main(["bench", "tasks", "--seeds", "x"]) == 2
    assert "--seeds" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "tasks", "--seeds", "1-2", "--trials", "2"])  # one or the other


def test_truth_visible_keypoints_land_on_their_own_rendered_mask():
    """The truth the benchmark measures against agrees with the renderer's instance mask, independently."""
    cfg = replace(PipelineConfig(task="stack", seed=100, n_rollouts=3, n_frames=16), lift_all=True)
    with Trial(cfg) as trial:
        trial.run_all(until="keypoints")
        trial.run_stage("rollouts")
        world, private, kp = trial.world, trial.sim_private, trial.outputs["keypoints"]
    renderer = renderer_for(world)
    on_mask = total = hidden = 0
    for i, truth in enumerate(private.rollouts):
        depth = rendered_depth(world, private, i)
        uv, z = project_tracks(world.camera, keypoint_tracks(world, private, i, kp, depth))
        shown = np.stack([truth.visible[world.index(n)] for n in kp.object_names], 1)
        vis = truth_visible(uv, z, shown, depth)
        hidden += int((shown & ~vis).sum())
        for t in range(depth.shape[0]):
            mask = renderer.render(truth.frame_state(t), depth_only=True)[2]
            for k in np.nonzero(vis[t])[0]:
                u, v = np.rint(uv[t, k]).astype(int)
                iid = world.objects[world.index(kp.object_names[k])].instance_id
                total += 1
                on_mask += bool((mask[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2] == iid).any())
    assert total > 100 and on_mask == total
    assert hidden > 0  # the gripper or another object covers some keypoints of shown objects
