"""The GPU check skips cleanly without a GPU and runs every backend's code path on CPU (--cpu-smoke)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from emboalign_viz.bench import gpu as gpu_check

SCRIPT = Path(__file__).with_name("check_backends.py")


def test_without_a_gpu_it_skips_with_a_message_and_exit_code_0(monkeypatch, capsys) -> None:
    torch = pytest.importorskip("torch")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert gpu_check.main([]) == 0
    out = capsys.readouterr().out
    assert "no CUDA GPU visible" in out and "skipping every backend" in out and "--cpu-smoke" in out


def test_cpu_smoke_runs_every_backend_code_path() -> None:
    pytest.importorskip("transformers")
    pytest.importorskip("diffusers")
    proc = subprocess.run([sys.executable, str(SCRIPT), "--cpu-smoke"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = [l for l in proc.stdout.splitlines() if l.startswith(gpu_check.PREFIX)]
    by_backend = {name: next(l for l in lines if f"] {name} " in l) for name in gpu_check.CHECKS}
    for name in ("vjepa2", "depth-anything-v2", "wan-i2v"):
        assert " OK " in by_backend[name] and gpu_check.TINY in by_backend[name], by_backend[name]
    assert "rollouts/s" in by_backend["vjepa2"] and "frames/s" in by_backend["depth-anything-v2"]
    assert "s/video" in by_backend["wan-i2v"]
    assert " OK " in by_backend["cotracker3"] or "no co-tracker checkout" in by_backend["cotracker3"]
    assert "0 failed" in lines[-1]


def test_a_failing_backend_is_reported_and_the_others_still_run(monkeypatch) -> None:
    pytest.importorskip("torch")

    def broken(*args):
        raise RuntimeError("CUDA error: out of memory (pretend)")

    monkeypatch.setitem(gpu_check.CHECKS, "vjepa2", broken)
    monkeypatch.setitem(gpu_check.CHECKS, "wan-i2v", lambda scene, device, budget, smoke, w: gpu_check.CheckResult(
        "wan-i2v", "ok", gpu_check.TINY, "1.0 s/video", "", 0.0))
    lines: list[str] = []
    results = gpu_check.run_checks(cpu_smoke=True, only=("vjepa2", "wan-i2v"), out=lines.append)
    assert [r.status for r in results] == ["fail", "ok"]
    assert "FAIL" in lines[-3] and "out of memory (pretend)" in lines[-3]
    assert "1 failed" in lines[-1]
