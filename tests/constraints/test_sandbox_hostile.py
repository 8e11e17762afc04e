"""The hostile corpus: every case gives a clear error within 1 s and nothing escapes."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from pipeline.constraints import Sandbox, SandboxConfig, parse_program
from pipeline.constraints.sandbox.compiled import CompiledProgram

from .hostile_corpus import CORPUS

IDS = [c[0] for c in CORPUS]


def _run(sb: Sandbox, source: str, marker) -> tuple[str, float, np.ndarray]:
    """(the error text for the case, seconds, values)."""
    program = parse_program(source.replace("MARKER", str(marker)))
    rng = np.random.default_rng(0)
    kp = rng.uniform(-1, 1, size=(6, 5, 3))
    t0 = time.monotonic()
    res = sb.evaluate(program, kp[:, 0], kp, np.zeros(5, bool))
    dt = time.monotonic() - t0
    texts = [program.program_error or ""] + [c.error or "" for c in program.constraints] + list(res.errors.values())
    return " | ".join(texts), dt, res.values


def test_corpus_is_big_enough():
    assert len(CORPUS) >= 25
    assert len(set(IDS)) == len(IDS)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("case", CORPUS, ids=IDS)
def test_hostile_case(case, sandbox, tmp_path):
    name, source, expected, where = case
    marker = tmp_path / "marker"
    program = parse_program(source.replace("MARKER", str(marker)))
    text, dt, values = _run(sandbox, source, marker)
    assert expected.lower() in text.lower(), f"{name}: expected {expected!r} in {text!r}"
    if where == "program":
        assert program.program_error and expected.lower() in program.program_error.lower()
    assert dt < 1.0, f"{name}: took {dt:.2f} s"
    assert np.isnan(values).all(), f"{name}: a hostile constraint produced a value"
    assert not marker.exists(), f"{name}: created a file outside the sandbox"
    # The sandbox is still usable afterwards.
    ok = parse_program("def goal_ok(end_effector, keypoints):\n    return float(keypoints[0][0])\n")
    kp = np.arange(6.0).reshape(1, 2, 3)
    res = sandbox.evaluate(ok, kp[:, 0], kp, np.zeros(2, bool))
    assert res.errors == {} and res.values[0, 0] == 0.0


@pytest.mark.timeout(60)
def test_corpus_from_a_worker_thread(tmp_path):
    """The app evaluates from a non-main thread: same errors, same time bounds."""
    marker = tmp_path / "marker"
    out: dict[str, tuple[str, float]] = {}
    failures: list[BaseException] = []

    def work():
        try:
            with Sandbox(SandboxConfig()) as sb:
                for name, source, _, _ in CORPUS:
                    text, dt, values = _run(sb, source, marker)
                    out[name] = (text, dt, bool(np.isnan(values).all()))
        except BaseException as exc:  # noqa: BLE001 - reported below
            failures.append(exc)

    th = threading.Thread(target=work)
    th.start()
    th.join(timeout=55)
    assert not th.is_alive() and not failures, failures
    for name, _, expected, _ in CORPUS:
        text, dt, all_nan = out[name]
        assert expected.lower() in text.lower(), f"{name}: {text!r}"
        assert dt < 1.0 and all_nan, name
    assert not marker.exists()


def test_worker_defends_without_the_validator(sandbox, tmp_path):
    """Defense in depth: code that skipped validation still finds no open/__import__ in the worker."""
    marker = tmp_path / "marker"
    source = (
        "def goal_open(end_effector, keypoints):\n"
        f"    open({str(marker)!r}, 'w').write('x')\n    return 0.0\n\n"
        "def goal_import(end_effector, keypoints):\n"
        "    return __import__('os').getpid()\n\n"
        "def goal_load(end_effector, keypoints):\n"
        f"    return np.load({str(marker)!r})\n"
    )
    program = parse_program(source)
    comp = CompiledProgram("bypass", program.names, {}, None, source, "", ())
    sandbox._compiled[comp.key] = comp
    sandbox._compiled_for = lambda p, c=comp: c  # the validator is bypassed for this program
    try:
        kp = np.zeros((2, 3, 3))
        res = sandbox.evaluate(program, kp[:, 0], kp, np.zeros(3, bool))
    finally:
        del sandbox._compiled_for
    assert np.isnan(res.values).all()
    assert "NameError" in res.errors["goal_open"]
    assert "NameError" in res.errors["goal_import"]
    assert "AttributeError" in res.errors["goal_load"]
    assert not marker.exists()


@pytest.mark.timeout(30)
def test_timeout_names_the_culprit_and_keeps_the_others(sandbox):
    source = (
        "def goal_a(end_effector, keypoints):\n    return 1.0\n\n"
        "def goal_spin(end_effector, keypoints):\n    while True:\n        pass\n\n"
        "def goal_b(end_effector, keypoints):\n    return 2.0\n"
    )
    program = parse_program(source)
    kp = np.zeros((3, 2, 3))
    t0 = time.monotonic()
    res = sandbox.evaluate(program, kp[:, 0], kp, np.zeros(2, bool))
    assert time.monotonic() - t0 < 2.0
    assert res.errors == {"goal_spin": "goal_spin: timed out after 0.5 s"}
    np.testing.assert_array_equal(res.values[:, 0], 1.0)
    np.testing.assert_array_equal(res.values[:, 2], 2.0)
    assert np.isnan(res.values[:, 1]).all()
    # The same version is not run again (instant), an edit is.
    t0 = time.monotonic()
    again = sandbox.evaluate(program, kp[:, 0], kp, np.zeros(2, bool))
    assert time.monotonic() - t0 < 0.3 and again.errors == res.errors
