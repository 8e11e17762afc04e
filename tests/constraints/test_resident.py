"""Resident inputs (`Sandbox.put_inputs` / `evaluate_inputs` / `rescore`) and the edit fast paths."""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

from emboalign_viz.bench.rescore import BENCH_METADATA, _body_edit_source, _loop_values, _rollouts, _source
from pipeline.constraints import Sandbox, SandboxConfig, parse_program, scope_mask, spatial_cost, spatial_costs
from pipeline.constraints.analysis import analyze
from pipeline.core.types import RolloutCost, Violation

N, T, K = 5, 9, 12


@pytest.fixture(scope="module")
def rollouts():
    ee, kp = _rollouts(N, T, K, seed=4)
    grasped = np.zeros(K, bool)
    grasped[[0, 1]] = True
    return ee, kp, grasped


def _same(a, b) -> None:
    np.testing.assert_array_equal(a.values, b.values)
    assert a.errors == b.errors and a.names == b.names
    assert a.vectorized == b.vectorized and a.per_constraint_vectorized == b.per_constraint_vectorized


def test_resident_inputs_equal_sending_arrays(sandbox, rollouts):
    ee, kp, grasped = rollouts
    inputs = sandbox.put_inputs(ee, kp, key="lifted")
    assert (inputs.rollouts, inputs.timesteps, inputs.rows, inputs.num_keypoints) == (N, T, N * T, K)
    assert inputs.wire_id in sandbox._worker.resident
    for edit in range(3):
        program = parse_program(_source(edit), metadata=BENCH_METADATA)
        sent = sandbox.evaluate(program, ee.reshape(-1, 3), kp.reshape(-1, K, 3), grasped)
        held = sandbox.evaluate_inputs(program, inputs, grasped)
        _same(sent, held)
        ref = _loop_values(_source(edit), ee, kp, grasped, program.names).reshape(N * T, -1)
        np.testing.assert_array_equal(held.values, ref)


def test_handle_is_a_copy(sandbox, rollouts):
    ee, kp, grasped = rollouts
    ee2, kp2 = ee.copy(), kp.copy()
    inputs = sandbox.put_inputs(ee2, kp2)
    program = parse_program(_source(0), metadata=BENCH_METADATA)
    before = sandbox.evaluate_inputs(program, inputs, grasped)
    kp2 += 1.0  # the caller's arrays change; the handle (and the worker's copy) do not
    assert not inputs.keypoints.flags.writeable
    _same(before, sandbox.evaluate_inputs(program, inputs, grasped))


def test_rescore_matches_rollout_by_rollout_costs(sandbox, rollouts):
    ee, kp, grasped = rollouts
    inputs = sandbox.put_inputs(ee, kp)
    program = parse_program(_source(1), metadata=BENCH_METADATA)
    rs = sandbox.rescore(program, inputs, grasped, rollouts=list(range(10, 10 + N)))
    res = sandbox.evaluate(program, ee.reshape(-1, 3), kp.reshape(-1, K, 3), grasped)
    mask = scope_mask(program, T)
    np.testing.assert_array_equal(rs.mask, mask)
    for i, c in enumerate(rs.costs):
        ref = spatial_cost(program, res.values[i * T : (i + 1) * T], mask, rollout=10 + i)
        assert (c.rollout, c.total, c.per_constraint, c.violations, c.errors) == (
            ref.rollout, ref.total, ref.per_constraint, ref.violations, ref.errors
        )
        np.testing.assert_array_equal(c.values, ref.values)


def test_rescore_merges_evaluation_errors(sandbox, rollouts):
    ee, kp, grasped = rollouts
    inputs = sandbox.put_inputs(ee, kp)
    src = (
        "def path_ok(end_effector, keypoints):\n    return float(keypoints[0][0]) - 10.0\n\n"
        "def goal_bad(end_effector, keypoints):\n    return keypoints[3]\n"
    )
    rs = sandbox.rescore(parse_program(src), inputs, grasped)
    assert len(rs.costs) == N
    for c in rs.costs:
        assert math.isinf(c.total) and "goal_bad" in c.errors and c.per_constraint["path_ok"] == 0.0
        assert c.errors["goal_bad"] == rs.result.errors["goal_bad"]


def _kill_worker(sb: Sandbox) -> None:
    os.kill(sb._worker.proc.pid, signal.SIGKILL)
    sb._worker.proc.wait(timeout=5)


def test_worker_respawn_resends_inputs_transparently(rollouts):
    ee, kp, grasped = rollouts
    program = parse_program(_source(2), metadata=BENCH_METADATA)
    with Sandbox(SandboxConfig()) as sb:
        inputs = sb.put_inputs(ee, kp)
        first = sb.evaluate_inputs(program, inputs, grasped)
        _kill_worker(sb)
        again = sb.evaluate_inputs(program, inputs, grasped)
        assert sb.respawns == 1
        _same(first, again)
        assert inputs.wire_id in sb._worker.resident  # re-sent with that call, resident again


def test_inputs_survive_a_time_out(rollouts):
    """A Python-level spin is stopped by the worker's own timer (no respawn, inputs stay); one stuck in C
    (no bytecode boundary for the timer) kills the worker, and a fresh one gets the inputs again."""
    ee, kp, grasped = rollouts
    spin = "def goal_spin(end_effector, keypoints):\n    while True:\n        pass\n"
    stuck = "def goal_stuck(end_effector, keypoints):\n    return float(sum(range(10 ** 12)))\n"
    program = parse_program(_source(3), metadata=BENCH_METADATA)
    with Sandbox(SandboxConfig(time_limit_s=0.3)) as sb:
        inputs = sb.put_inputs(ee, kp)
        ok = sb.evaluate_inputs(program, inputs, grasped)
        t0 = time.monotonic()
        hung = sb.evaluate_inputs(parse_program(spin), inputs, grasped)
        assert time.monotonic() - t0 < 2.0 and "timed out" in hung.errors["goal_spin"]
        assert sb.respawns == 0 and inputs.wire_id in sb._worker.resident
        t0 = time.monotonic()
        hung = sb.evaluate_inputs(parse_program(stuck), inputs, grasped)
        assert time.monotonic() - t0 < 3.0 and "timed out" in hung.errors["goal_stuck"]
        assert sb.respawns == 1 and inputs.wire_id not in sb._worker.resident
        _same(ok, sb.evaluate_inputs(program, inputs, grasped))  # a fresh worker, inputs sent again
        assert inputs.wire_id in sb._worker.resident


def test_worker_that_lost_the_inputs_gets_them_again(sandbox, rollouts):
    ee, kp, grasped = rollouts
    inputs = sandbox.put_inputs(ee, kp)
    program = parse_program(_source(4), metadata=BENCH_METADATA)
    first = sandbox.evaluate_inputs(program, inputs, grasped)
    sandbox.release_inputs(inputs)  # dropped with the next request...
    assert inputs.wire_id not in sandbox._worker.resident
    _same(first, sandbox.evaluate_inputs(program, inputs, grasped))  # ...which sends them inline
    # The parent believes they are resident but the worker forgot them: it asks, the parent re-sends.
    sandbox._worker.drops.append(inputs.wire_id)
    sandbox.evaluate(program, ee[0], kp[0], grasped)
    assert inputs.wire_id in sandbox._worker.resident
    _same(first, sandbox.evaluate_inputs(program, inputs, grasped))


def test_inputs_over_the_budget_are_sent_every_time(rollouts):
    ee, kp, grasped = rollouts
    program = parse_program(_source(5), metadata=BENCH_METADATA)
    with Sandbox(SandboxConfig(max_resident_mb=0)) as sb:
        inputs = sb.put_inputs(ee, kp)
        assert inputs.wire_id not in sb._worker.resident
        res = sb.evaluate_inputs(program, inputs, grasped)
        assert inputs.wire_id not in sb._worker.resident
        _same(res, sb.evaluate(program, ee.reshape(-1, 3), kp.reshape(-1, K, 3), grasped))


def test_resident_inputs_cannot_be_written(sandbox, rollouts):
    """A constraint that writes its inputs gets copies; the resident arrays never change."""
    ee, kp, grasped = rollouts
    inputs = sandbox.put_inputs(ee, kp)
    writer = (
        "def goal_write(end_effector, keypoints):\n"
        "    keypoints[0] = keypoints[0] + 100.0\n"
        "    end_effector += 5.0\n"
        "    return float(keypoints[0][0])\n\n"
        "def goal_read(end_effector, keypoints):\n    return float(keypoints[0][0] + end_effector[0])\n"
    )
    res = sandbox.evaluate_inputs(parse_program(writer), inputs, grasped)
    flat_kp, flat_ee = kp.reshape(-1, K, 3), ee.reshape(-1, 3)
    np.testing.assert_allclose(res.values[:, 0], flat_kp[:, 0, 0] + 100.0)
    np.testing.assert_array_equal(res.values[:, 1], flat_kp[:, 0, 0] + flat_ee[:, 0])
    again = sandbox.evaluate_inputs(parse_program(writer.replace("100.0", "200.0")), inputs, grasped)
    np.testing.assert_array_equal(again.values[:, 1], flat_kp[:, 0, 0] + flat_ee[:, 0])


def test_edits_reuse_checks_of_unchanged_defs_and_stay_exact(sandbox, rollouts):
    ee, kp, grasped = rollouts
    inputs = sandbox.put_inputs(ee, kp)
    for src in (_source(7), _source(8), _body_edit_source(1), _body_edit_source(2)):
        program = parse_program(src, metadata=BENCH_METADATA)
        res = sandbox.evaluate_inputs(program, inputs, grasped)
        assert res.vectorized and not res.errors
        np.testing.assert_array_equal(res.values, _loop_values(src, ee, kp, grasped, program.names).reshape(N * T, -1))


def test_cached_body_check_still_refuses_what_changed():
    ok = "X = 1.0\n\ndef goal_a(end_effector, keypoints):\n    return X\n"
    assert parse_program(ok).constraints[0].error is None
    # Same def text at the same line, but X is gone: the name check must run again.
    bad = "Y = 1.0\n\ndef goal_a(end_effector, keypoints):\n    return X\n"
    assert "'X' is not allowed" in parse_program(bad).constraints[0].error
    # A changed body at the same line is checked again.
    evil = "X = 1.0\n\ndef goal_a(end_effector, keypoints):\n    return open('f')\n"
    assert "open" in parse_program(evil).constraints[0].error


@pytest.mark.parametrize("newline", ["\n", "\r\n", "\r"])
def test_chunks_follow_the_tokenizer_lines(newline):
    src = newline.join([
        "A = 1; B = 2", "", "def goal_a(end_effector, keypoints):", '    """Doc."""',
        "    s = '''x\fy'''", "    return A + B + len(s)", "C = (1,", "     2)", "",
    ])
    mod = analyze(src)
    assert mod.error is None and mod.chunks is not None
    assert [first for first, _ in mod.chunks] == [1, 3, 7]


def test_bad_def_is_not_sent_to_the_worker():
    src = "def goal_ok(end_effector, keypoints):\n    return 0.0\n\ndef goal_bad(end_effector, keypoints=open('x')):\n    return 1.0\n"
    mod = analyze(src)
    assert mod.chunks is not None and all("open" not in text for _, text in mod.chunks)


def test_spatial_costs_equal_one_rollout_at_a_time():
    program = parse_program(_source(0), metadata=BENCH_METADATA)
    rng = np.random.default_rng(9)
    for trial in range(20):
        v = rng.normal(0, 0.1, size=(4, 7, 6))
        if trial % 2:
            v[rng.random(v.shape) < 0.1] = np.nan
        mask = scope_mask(program, 7) if trial % 3 else rng.random((7, 6)) < 0.5
        errors = {"stage1_path_constraint1": "stage1_path_constraint1: boom"} if trial % 4 == 0 else None
        many = spatial_costs(program, v, mask, [3, 4, 5, 6], errors)
        for i, c in enumerate(many):
            one = _reference_cost(program, v[i], mask, 3 + i, errors)
            assert (c.rollout, c.per_constraint, c.violations, c.errors) == (
                one.rollout, one.per_constraint, one.violations, one.errors
            )
            assert c.total == one.total or (math.isinf(c.total) and math.isinf(one.total))


def _reference_cost(program, values, mask, rollout, errors) -> RolloutCost:
    """Eq. 2 written plainly, one constraint at a time."""
    per, viol, errs = {}, [], {}
    for c, name in enumerate(program.names):
        col, m = values[:, c], mask[:, c]
        nan = np.isnan(col)
        why = (errors or {}).get(name) or f"{name}: no value (NaN)"
        if (nan & m).any():
            ts = np.flatnonzero(nan & m)
            errs[name] = f"{why} -> counted as violated (cost inf) at t = {', '.join(str(int(t)) for t in ts[:8])}" + (
                f", ... ({ts.size} timesteps)" if ts.size > 8 else ""
            )
            per[name] = math.inf
            viol.append(Violation(name, tuple(int(t) for t in ts), math.inf, math.inf))
            continue
        if nan.any():
            ts = np.flatnonzero(nan)
            errs[name] = f"{why} at t = {', '.join(str(int(t)) for t in ts[:8])}" + (
                f", ... ({ts.size} timesteps)" if ts.size > 8 else ""
            ) + " (outside its scope; not counted)"
        scoped = np.where(m & ~nan, col, -np.inf)
        hinge = np.maximum(scoped, 0.0)
        per[name] = float(np.sum(hinge * hinge))
        if (scoped > 0).any():
            viol.append(Violation(name, tuple(int(t) for t in np.flatnonzero(scoped > 0)), float(scoped.max()), per[name]))
    total = math.inf if any(math.isinf(x) for x in per.values()) else math.fsum(per.values())
    return RolloutCost(rollout, total, per, values.copy(), tuple(viol), errs)
