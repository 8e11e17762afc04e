"""The private SciPy SLSQP core: checked at import; on a mismatch the joint solver runs, with one warning."""

import importlib
import warnings

import numpy as np
import pytest
import scipy
import scipy.optimize._slsqp_py as slsqp_py
import scipy.optimize._slsqplib as slsqplib

from emboalign_viz.bench.optimize import bench_problem
from pipeline.core.config import OptimizeConfig
from pipeline.optimize import METHOD, METHOD_JOINT, optimize, slsqp_core


def _args(T=10):
    p = bench_problem(T=T, seed=2)
    return (p["xi0"], p["keypoints"], p["grasped"], p["evaluator"], p["mask"], p["names"], OptimizeConfig())


def _run_recording_warnings(args, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        traj, trace = optimize(*args, **kw)
    return traj, trace, [w for w in caught if issubclass(w.category, RuntimeWarning)]


# The two set-ups below are written out in full, not made by one factory: the shim reads the state keys
# and array sizes from the *source* of SciPy's `_minimize_slsqp` (inspect.getsource + ast), so a
# stand-in must spell its assignments the way SciPy's own source does.


def _setup_with_a_new_state_key(n, m, meq, mieq, acc, maxiter):
    """SciPy's SLSQP set-up as a later version might write it: one state key more."""
    state_dict = {"acc": acc, "alpha": 0.0, "f0": 0.0, "gs": 0.0, "h1": 0.0, "h2": 0.0, "h3": 0.0,
                  "h4": 0.0, "t": 0.0, "t0": 0.0, "tol": 10.0 * acc, "exact": 0, "inconsistent": 0,
                  "reset": 0, "iter": 0, "itermax": int(maxiter), "line": 0, "m": m, "meq": meq,
                  "mode": 0, "n": n, "beta": 0.0}
    indices = np.zeros([max(m + 2 * n + 2, 1)], dtype=np.int32)
    buffer_size = n * (n + 1) // 2 + 3 * m * n - (m + 5 * n + 7) * meq + 9 * m + 8 * n * n + 35 * n + meq * meq + 28
    if mieq == 0:
        buffer_size += 2 * n * (n + 1)
    buffer = np.zeros(max(buffer_size, 1), dtype=np.float64)
    mult = np.zeros([max(1, m + 2 * n + 2)], dtype=np.float64)
    C = np.zeros([max(1, m), n], dtype=np.float64, order="F")
    d = np.zeros([max(1, m)], dtype=np.float64)
    return state_dict, indices, buffer, mult, C, d


def _setup_with_a_bigger_buffer(n, m, meq, mieq, acc, maxiter):
    """SciPy's SLSQP set-up as a later version might write it: a larger work buffer."""
    state_dict = {"acc": acc, "alpha": 0.0, "f0": 0.0, "gs": 0.0, "h1": 0.0, "h2": 0.0, "h3": 0.0,
                  "h4": 0.0, "t": 0.0, "t0": 0.0, "tol": 10.0 * acc, "exact": 0, "inconsistent": 0,
                  "reset": 0, "iter": 0, "itermax": int(maxiter), "line": 0, "m": m, "meq": meq,
                  "mode": 0, "n": n}
    indices = np.zeros([max(m + 2 * n + 2, 1)], dtype=np.int32)
    buffer_size = n * (n + 1) // 2 + 3 * m * n - (m + 5 * n + 7) * meq + 9 * m + 8 * n * n + 36 * n + meq * meq + 28
    if mieq == 0:
        buffer_size += 2 * n * (n + 1)
    buffer = np.zeros(max(buffer_size, 1), dtype=np.float64)
    mult = np.zeros([max(1, m + 2 * n + 2)], dtype=np.float64)
    C = np.zeros([max(1, m), n], dtype=np.float64, order="F")
    d = np.zeros([max(1, m)], dtype=np.float64)
    return state_dict, indices, buffer, mult, C, d


def _slsqp_with_the_old_signature(S, funx, gradx, C, d, sol, xl, xu, buffer, indices):
    """A core that takes ten arguments (no multipliers), as its docstring says."""


def test_the_installed_scipy_matches_and_the_core_runs(monkeypatch):
    assert slsqp_core.CORE_OK, slsqp_core.CORE_REASON
    assert slsqp_core.CORE_REASON == ""
    keys, shapes = slsqp_core.scipy_setup(6)
    assert keys == set(slsqp_core.STATE_KEYS) and shapes == slsqp_core.block_shapes(6)
    calls = []
    core = slsqp_core._core

    def counting_core(*a):
        calls.append(len(a))
        return core(*a)

    monkeypatch.setattr(slsqp_core, "_core", counting_core)
    _, trace, runtime_warnings = _run_recording_warnings(_args())
    assert trace.params["method"] == METHOD and trace.success
    assert calls and set(calls) == {11}
    assert not runtime_warnings


@pytest.mark.parametrize(
    "setup, reason",
    [(_setup_with_a_new_state_key, "state keys differ"), (_setup_with_a_bigger_buffer, "work-array shapes")],
)
def test_a_changed_state_layout_falls_back_to_the_joint_solver(monkeypatch, setup, reason):
    monkeypatch.setattr(slsqp_py, "_minimize_slsqp", setup)
    ok, why = slsqp_core.check_core()
    assert not ok and reason in why
    monkeypatch.setattr(slsqp_core, "CORE_OK", ok)
    monkeypatch.setattr(slsqp_core, "CORE_REASON", why)
    args = _args()
    traj, trace, runtime_warnings = _run_recording_warnings(args)
    assert len(runtime_warnings) == 1
    text = str(runtime_warnings[0].message)
    assert f"scipy {scipy.__version__}" in text and reason in text
    assert trace.params["method"] == METHOD_JOINT and "solved jointly" in trace.message
    # a valid result, the joint solver's own
    traj_j, trace_j, none = _run_recording_warnings(args, solver="joint")
    assert not none
    assert trace.success and trace.objective[-1] < trace.objective[0]
    np.testing.assert_array_equal(trace.iterates, trace_j.iterates)
    np.testing.assert_array_equal(traj.T_world_ee, traj_j.T_world_ee)


@pytest.fixture
def reload_shim():
    """Re-import the shim after the test's patches, and once more with them undone."""
    with pytest.MonkeyPatch.context() as mp:
        yield mp
    importlib.reload(slsqp_core)
    assert slsqp_core.CORE_OK


@pytest.mark.parametrize("patch", ["old signature", "missing"])
def test_a_changed_core_is_found_at_import(reload_shim, patch):
    if patch == "old signature":
        reload_shim.setattr(slsqplib, "slsqp", _slsqp_with_the_old_signature)
    else:
        reload_shim.delattr(slsqplib, "slsqp")
    importlib.reload(slsqp_core)
    assert not slsqp_core.CORE_OK
    assert ("TypeError" if patch == "old signature" else "missing") in slsqp_core.CORE_REASON
    traj, trace, runtime_warnings = _run_recording_warnings(_args(T=8))
    assert len(runtime_warnings) == 1 and scipy.__version__ in str(runtime_warnings[0].message)
    assert trace.params["method"] == METHOD_JOINT
    assert trace.success and trace.objective[-1] < trace.objective[0]
    assert traj.T_world_ee.shape == (8, 4, 4) and np.isfinite(traj.T_world_ee).all()
