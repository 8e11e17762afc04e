"""The stage packages' API: backend tables by name, stage functions usable without a Trial, light imports."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pipeline import (
    constraints,
    depth,
    execute,
    grasp,
    keypoints,
    observation,
    optimize,
    plausibility,
    retarget,
    rollouts,
    selection,
    tracking,
)
from pipeline.constraints import RecordedProgramWriter, write_program
from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.depth.files import FileDepth
from pipeline.graph.backends import KINDS, STAGE_BACKENDS, build_backend, load
from pipeline.keypoints import KeypointConfig, propose_keypoints
from pipeline.observation import TabletopCamera, TabletopConfig, observe_scene
from pipeline.rollouts import EmbeddedVideoModel, propose_rollouts
from pipeline.rollouts.folder import FolderVideos

PACKAGES = (observation, keypoints, constraints, rollouts, plausibility, tracking, depth, selection, grasp, retarget,
            optimize, execute)


def test_every_backend_name_points_at_its_class():
    for pkg in PACKAGES:
        assert pkg.BACKENDS, pkg.__name__
        for name, spec in pkg.BACKENDS.items():
            module, _, attr = spec.partition(":")
            assert module.startswith(pkg.__name__ + "."), (name, spec)
            assert callable(load(spec)), (name, spec)


def test_the_flags_take_the_same_names_as_before():
    assert KINDS == {
        "plausibility": ("embedded", "vjepa2"),
        "tracking": ("embedded", "cotracker3"),
        "depth": ("embedded", "depth-anything", "files", "command"),
        "video": ("embedded", "folder", "wan", "command"),
        "vlm": ("embedded", "openai"),
        "grasp": ("embedded", "contact-graspnet"),
    }
    for stage, table in STAGE_BACKENDS.items():
        for name, spec in table.items():
            if name != "embedded":
                assert hasattr(load(spec), "from_choice"), (stage, name)


def test_a_choice_builds_its_backend_without_loading_a_model(tmp_path):
    cfg = PipelineConfig()
    videos = build_backend("video", f"folder:{tmp_path}", "cpu", cfg)
    assert isinstance(videos, FolderVideos) and videos.name == f"folder:{tmp_path.name}"
    files = build_backend("depth", f"files:{tmp_path}", "cpu", cfg)
    assert isinstance(files, FileDepth) and files.name == f"files:{tmp_path.name}"
    vlm = build_backend("vlm", "openai:some-model", "cpu", cfg)
    assert vlm.config.model == "some-model"


def test_importing_the_stage_packages_loads_no_real_adapter():
    adapters = ["pipeline.plausibility.vjepa2", "pipeline.tracking.cotracker3", "pipeline.depth.depth_anything",
                "pipeline.rollouts.wan", "pipeline.observation.sam", "pipeline.grasp.contact_graspnet"]
    code = ("import sys, pipeline.graph\n"
            f"print([m for m in {adapters!r} + ['transformers', 'diffusers'] if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_embedded_stages_run_as_plain_functions():
    ctx = StageContext()
    camera = TabletopCamera(TabletopConfig(task="stack", seed=0))
    obs = observe_scene(camera, ctx)
    assert obs.backend == camera.name == "embedded:sim-tabletop"
    kp = propose_keypoints(obs, KeypointConfig(), ctx)
    program, meta = write_program(RecordedProgramWriter(camera.world), obs, kp, ctx, version=3, parent_version=2)
    assert program.backend == "embedded:recorded-program" and program.origin == "vlm"
    assert (program.version, program.parent_version) == (3, 2)
    assert program.constraints and program.program_error is None
    assert meta["grasp_keypoint"] == program.grasp_keypoint
    video = EmbeddedVideoModel(camera.world)
    rs = propose_rollouts(video, obs, 2, 8, 0, ctx)
    assert rs.backend == "embedded:sim-vgm" and rs.count == 2
    assert all(r.frames.shape == (8, obs.camera.height, obs.camera.width, 3) for r in rs.rollouts)
    assert video.private is not None and len(video.private.labels) == 2


def test_a_given_world_of_another_task_is_not_reused():
    first = TabletopCamera(TabletopConfig(task="stack", seed=0))
    assert TabletopCamera(TabletopConfig(task="stack", seed=0), first.world).world is first.world
    other = TabletopCamera(TabletopConfig(task="pour", seed=0), first.world)
    assert other.world.task == "pour"


def test_grasp_stage_needs_a_grasp_keypoint():
    ctx = StageContext()
    camera = TabletopCamera(TabletopConfig(task="stack", seed=0))
    obs = observe_scene(camera, ctx)
    kp = propose_keypoints(obs, KeypointConfig(), ctx)
    program = constraints.parse_program("def c(end_effector, keypoints):\n    return 0.0\n")
    with pytest.raises(RuntimeError, match="names no grasp keypoint"):
        grasp.grasp_program_object(grasp.AntipodalGrasp(), obs, kp, program, ctx)
    program, _ = write_program(RecordedProgramWriter(camera.world), obs, kp, ctx)
    g = grasp.grasp_program_object(grasp.AntipodalGrasp(), obs, kp, program, ctx)
    assert g.object_name == obs.instance_names[int(kp.instance_ids[program.grasp_keypoint])]
    assert np.isfinite(g.T_world_grasp).all()
