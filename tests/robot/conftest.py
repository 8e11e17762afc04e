"""Fixtures for the Dobot protocol tests: a simulated controller per test on its own loopback address
(127.0.0.2, 127.0.0.3, ...) with the fixed ports 29999/30004."""

from __future__ import annotations

import pytest

from pipeline.robot.client import DobotClient
from pipeline.robot.simulator import SimController

from .helpers import free_host


@pytest.fixture
def host() -> str:
    return free_host()


@pytest.fixture
def sim(host):
    with SimController(host) as s:
        yield s


@pytest.fixture
def client(sim):
    with DobotClient(sim.host, timeout_s=2.0) as c:
        yield c
