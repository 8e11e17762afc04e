"""One synthetic real-looking scene on disk, shared by the import tests (files are never modified)."""

from __future__ import annotations

import pytest

from pipeline.keypoints.proposal import propose_keypoints
from tests.scene_import._scene import write_program, write_rollouts, write_scene


@pytest.fixture(scope="session")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("scene"))


@pytest.fixture(scope="session")
def rollout_files(scene):
    """(videos folder, depth folder): 3 rollouts of 37 frames at 10 fps, 400x300."""
    return write_rollouts(scene, n=3, t=37, fps=10.0, size=(400, 300))


@pytest.fixture(scope="session")
def program_file(scene):
    return write_program(scene, propose_keypoints(scene.obs))
