"""The Eq. 6 benchmark: its problem, its numpy and program evaluators, and ours against plain SLSQP."""

import numpy as np

from emboalign_viz.bench.optimize import (
    BENCH_NAMES,
    BENCH_PROGRAM,
    baseline_slsqp,
    bench_evaluator,
    bench_optimize,
    bench_problem,
)
from pipeline.core.config import OptimizeConfig
from pipeline.optimize import METHOD, optimize


def test_matches_the_finite_difference_baseline():
    p = bench_problem(T=10)
    cfg = OptimizeConfig()
    args = (p["xi0"], p["keypoints"], p["grasped"], p["evaluator"], p["mask"])
    _, trace = optimize(*args, p["names"], cfg)
    _, base_obj = baseline_slsqp(*args, cfg)
    assert trace.objective[-1] < trace.objective[0]
    assert trace.objective[-1] <= base_obj * 1.01


def test_bench_reports_both_solvers():
    out = bench_optimize(T=12)
    assert out["T"] == 12 and out["constraints"] == 6
    assert out["ours_obj"] <= out["baseline_obj"] * 1.01
    assert out["ours"]["evaluator_calls"] < out["baseline"]["evaluator_calls"]
    assert out["ours"]["method"] == METHOD
    assert {"speedup", "ours_s", "baseline_s"} <= set(out)


def test_bench_program_matches_the_numpy_evaluator():
    ns = {"np": np}
    exec(BENCH_PROGRAM, ns)  # trusted test code; the app runs programs only in the sandbox
    rng = np.random.default_rng(0)
    ee, kp = rng.normal(size=(5, 3)) * 0.1, rng.normal(size=(5, 8, 3)) * 0.1
    per_config = np.array([[ns[n](ee[b], kp[b]) for n in BENCH_NAMES] for b in range(5)])
    np.testing.assert_allclose(per_config, bench_evaluator(ee, kp), atol=1e-15)


def test_bench_with_an_evaluator_factory():
    seen = []

    def factory(program, grasped):
        seen.append((program.names, grasped.sum()))
        return bench_evaluator

    out = bench_optimize(T=8, evaluator_factory=factory)
    assert seen and seen[0] == (BENCH_NAMES, 4)
    assert out["ours_obj"] <= out["baseline_obj"] * 1.01
