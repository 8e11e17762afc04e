"""A session written before the one-package-per-stage layout still opens, validates and re-scores.

The fixture was made by the previous layout's code (see fixtures/README.md); nothing here regenerates
it, so a change to the session format or to a stored dataclass that breaks old sessions fails here.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from emboalign_viz.app.restore import stale_in_session, trial_from_session
from emboalign_viz.store import Session, validate_session
from pipeline.core.types import STAGES, Execution, OptimizeResult, SelectionResult

FIXTURE = Path(__file__).parent / "fixtures" / "pre_layout_session"


@pytest.fixture
def old_session(tmp_path: Path) -> Session:
    """A copy of the fixture, so that a test that writes cannot change it."""
    path = tmp_path / FIXTURE.name
    shutil.copytree(FIXTURE, path)
    return Session.load(path)


def test_it_validates_against_the_current_schema(old_session):
    assert validate_session(old_session.path) == []


def test_every_stage_output_loads_as_the_current_dataclasses(old_session):
    for stage in STAGES:
        assert old_session.latest_record(stage, "done") is not None, stage
    selection = old_session.load_output("selection")
    assert isinstance(selection, SelectionResult)
    assert selection.selection.accepted == 1
    opt = old_session.load_output("optimize")
    assert isinstance(opt, OptimizeResult)
    assert opt.trajectory.T_world_ee.shape == (16, 4, 4)
    execution = old_session.load_output("execute")
    assert isinstance(execution, Execution)
    assert execution.verdict.success is True
    assert old_session.load_output("rollouts").count == 2


def test_the_current_graph_computes_the_fingerprints_the_old_one_stored(old_session):
    """Every stage but optimize (and execute, below it) hashes what it hashed then: the session keeps
    the embedded plausibility and tracking backends its records name. The optimizer changed since (the
    keypoints off the grasped object follow the rollout, `"scene": "rollout"`), so its fingerprint does."""
    with trial_from_session(old_session) as trial:
        assert trial.backends.plausibility.name == "embedded:fixed-features+linear-predictor"
        assert trial.backends.tracker.name == "embedded:opencv-lk"
        for stage in STAGES:
            stored = old_session.latest_record(stage, "done")
            if stage in ("optimize", "execute"):
                assert trial.fingerprint(stage) != stored.inputs, stage
            else:
                assert trial.fingerprint(stage) == stored.inputs, stage
    assert stale_in_session(old_session) == {}  # the session itself is consistent


def test_the_restored_trial_rescores_the_stored_costs_exactly(old_session):
    stored = {c.rollout: c for c in old_session.load_output("selection").costs}
    with trial_from_session(old_session) as trial:
        trial._cost_cache.clear()
        fresh = trial.costs_for(sorted(stored))
    for i, cost in stored.items():
        assert fresh[i].total == cost.total
        np.testing.assert_array_equal(fresh[i].values, cost.values)


def test_the_restored_trial_runs_the_optimizer_to_the_stored_trajectory(old_session):
    stored = old_session.load_output("optimize")
    with trial_from_session(old_session) as trial:
        again = trial.optimize_from(trial.outputs["retarget"])
    # The rollout's red block does not move, but its lifted track sits about 2 mm above the observation's
    # keypoints at the end: the last pose, which the goal sets, moves by that much; the rest stays.
    a, b = again.trajectory.T_world_ee, stored.trajectory.T_world_ee
    np.testing.assert_allclose(a[:-1], b[:-1], atol=1e-4)
    assert np.abs(a[-1, :3, 3] - b[-1, :3, 3]).max() < 0.003
    np.testing.assert_allclose(a[-1, :3, :3], b[-1, :3, :3], atol=1e-3)
