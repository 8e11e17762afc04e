"""Fixtures for the constraint tests: one sandbox worker shared by a module."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.constraints import Sandbox, SandboxConfig


@pytest.fixture(scope="module")
def sandbox():
    with Sandbox(SandboxConfig()) as sb:
        yield sb


@pytest.fixture()
def scene():
    """(ee (B,3), keypoints (B,K,3), grasped (K,)) for B = 40 rows of K = 10 keypoints."""
    rng = np.random.default_rng(3)
    kp = rng.uniform(-0.5, 0.5, size=(40, 10, 3))
    ee = kp[:, 1] + rng.normal(0, 0.02, size=(40, 3))
    grasped = np.zeros(10, bool)
    grasped[[0, 1]] = True
    return ee, kp, grasped
