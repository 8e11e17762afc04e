"""Bounded everything: messages, replies, program size, time per constraint and per evaluation."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pipeline.constraints import Sandbox, SandboxConfig, parse_program
from pipeline.constraints.parse import ProgramLimits
from pipeline.constraints.sandbox.caps import MESSAGE_CHARS, TRUNCATED, cap_text


def _defs(n: int, body: str, prefix: str = "goal_") -> str:
    return "".join(f"def {prefix}{i}(end_effector, keypoints):\n    {body}\n\n" for i in range(n))


def _eval(sb: Sandbox, program, rows: int = 1):
    kp = np.zeros((rows, 2, 3))
    return sb.evaluate(program, kp[:, 0], kp, np.zeros(2, bool))


SPIN = "while True:\n        pass\n    return 0.0"
STUCK = "return float(sum(range(10 ** 12)))"  # in C: the worker's timer cannot stop it, the parent kills


def test_cap_text():
    assert cap_text("short") == "short"
    long = cap_text("x" * 10**6)
    assert len(long) == MESSAGE_CHARS and long.endswith(TRUNCATED)
    assert len(cap_text("y" * 300, 100)) == 100


@pytest.mark.timeout(30)
def test_huge_error_messages_are_capped(sandbox):
    program = parse_program(_defs(3, 'assert False, "a" * (3 * 10**7)\n    return 0.0'))
    t0 = time.monotonic()
    res = _eval(sandbox, program, rows=40)  # 40 rows x 3 constraints x 30 MB, never built in full
    assert time.monotonic() - t0 < 10
    assert set(res.errors) == set(program.names)
    for err in res.errors.values():
        assert "AssertionError: aaaa" in err and err.endswith(TRUNCATED) and len(err) <= MESSAGE_CHARS


@pytest.mark.timeout(30)
def test_a_reply_over_the_cap_is_refused_not_buffered():
    """A program that got past the first layer forges a 1 GiB reply header: the parent refuses it."""
    forge = (
        "def _os():\n    for c in ().__class__.__base__.__subclasses__():\n"
        "        if c.__name__ == '_wrap_close':\n            return c.__init__.__globals__\n\n"
        "def goal_forge(end_effector, keypoints):\n    g = _os()\n"
        "    out = g['sys'].modules['worker']._OUT\n"
        "    g['write'](out, (1 << 30).to_bytes(4, 'big') + (0).to_bytes(4, 'big'))\n    return 0.0\n\n"
        "def goal_after(end_effector, keypoints):\n    return 2.0\n"
    )
    with Sandbox(SandboxConfig(test_only_skip_ast_check=True)) as sb:
        res = _eval(sb, parse_program(forge))
        assert "a reply over the cap" in res.errors["goal_forge"], res.errors
        assert sb.respawns == 1 and res.values[0, 1] == 2.0  # a fresh worker finished the rest


def test_program_caps_refuse_at_once_and_name_the_cap():
    over = parse_program(_defs(65, "return 0.0"))
    assert over.constraints == () and "over the cap of 64 (ProgramLimits.max_constraints)" in over.program_error
    assert parse_program(_defs(64, "return 0.0")).program_error is None
    t0 = time.monotonic()
    big = parse_program("# " + "x" * 300_000 + "\n" + _defs(1, "return 0.0"))
    assert time.monotonic() - t0 < 0.5
    assert big.constraints == () and "(ProgramLimits.max_chars)" in big.program_error
    small = ProgramLimits(max_constraints=2, max_chars=10_000)
    assert "over the cap of 2" in parse_program(_defs(3, "return 0.0"), limits=small).program_error


@pytest.mark.timeout(30)
def test_the_sandbox_enforces_its_own_caps():
    """The host never trusts the caller's parse: a program accepted by default caps is refused by tighter ones."""
    program = parse_program(_defs(3, "return 0.0"))
    assert program.program_error is None
    with Sandbox(SandboxConfig(program_limits=ProgramLimits(max_constraints=2))) as sb:
        res = _eval(sb, program)
    assert set(res.errors) == set(program.names)
    assert all("ProgramLimits.max_constraints" in e for e in res.errors.values())


def test_deadline_scales_with_rows_inside_the_budget():
    cfg = SandboxConfig()
    assert cfg.per_constraint_s(1) < cfg.per_constraint_s(20_000) <= cfg.budget_s(20_000)
    assert cfg.budget_s(1) < cfg.budget_s(20_000) <= cfg.max_eval_budget_s
    assert cfg.budget_s(10**9) == cfg.max_eval_budget_s and cfg.per_constraint_s(10**9) <= cfg.max_eval_budget_s


@pytest.mark.timeout(30)
def test_64_hanging_constraints_end_within_the_budget(sandbox):
    program = parse_program(_defs(64, SPIN))
    budget = sandbox.config.budget_s(1)
    t0 = time.monotonic()
    res = _eval(sandbox, program)
    took = time.monotonic() - t0
    assert took < budget + 1.0, f"{took:.2f} s for a budget of {budget} s"
    assert set(res.errors) == set(program.names) and np.isnan(res.values).all()
    timed_out = [n for n, e in res.errors.items() if "timed out after" in e]
    cut = [n for n, e in res.errors.items() if "cut off together" in e]
    assert timed_out and cut and len(timed_out) + len(cut) == 64
    assert "time budget of 2 s ran out" in res.errors[cut[0]]


@pytest.mark.timeout(30)
def test_stuck_in_c_constraints_also_end_within_the_budget():
    """The worker's timer cannot stop these: the parent kills and respawns, still inside the budget."""
    cfg = SandboxConfig()
    with Sandbox(cfg) as sb:
        program = parse_program(_defs(8, STUCK) + "def goal_ok(end_effector, keypoints):\n    return 1.0\n")
        t0 = time.monotonic()
        res = _eval(sb, program)
        took = time.monotonic() - t0
    assert took < cfg.budget_s(1) + cfg.per_constraint_s(1) + cfg.kill_grace_s + 1.0, took
    assert len(res.errors) == 9 and np.isnan(res.values).all()
    assert any("the worker was killed" in e for e in res.errors.values())


@pytest.mark.timeout(30)
def test_good_constraints_after_a_hang_still_run(sandbox):
    program = parse_program(_defs(2, SPIN, "goal_spin") + _defs(3, "return 1.0", "goal_ok"))
    res = _eval(sandbox, program, rows=5)
    assert set(res.errors) == {"goal_spin0", "goal_spin1"}
    np.testing.assert_array_equal(res.values[:, 2:], 1.0)


@pytest.mark.timeout(30)
def test_a_time_out_is_remembered_for_that_version_only(sandbox):
    source = _defs(1, SPIN)
    v1 = parse_program(source, version=1)
    first = _eval(sandbox, v1)
    assert "timed out" in first.errors["goal_0"]
    t0 = time.monotonic()
    assert _eval(sandbox, v1).errors == first.errors  # the same version and batch: remembered
    assert time.monotonic() - t0 < 0.3
    for program, rows in ((parse_program(source, version=2), 1), (v1, 3)):  # a new version; another batch
        t0 = time.monotonic()
        again = _eval(sandbox, program, rows)
        assert time.monotonic() - t0 >= 0.4 and "timed out" in again.errors["goal_0"]
