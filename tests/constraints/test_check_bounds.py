"""`constraints check` on the reviewers' hostile programs: time, printed output and resident memory bounded.

Targets (issue 13): under 30 s, under 256 KB printed, under 1.5 GB resident, for each of: three
constraints failing with a 30 MB assertion message, 200 constraints that loop forever, 2,000 trivial
constraints. These are behaviour bounds (a runaway program must not take the tool down), not speed
benchmarks. The CLI function runs in a child interpreter, which samples the resident memory of itself and
its sandbox workers together.
"""

from __future__ import annotations

import json
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import pytest

from emboalign_viz.cli.constraints import cmd_constraints

REPO = Path(__file__).resolve().parents[2]

PROGRAMS = {
    "asserts-30MB": "".join(
        f'def goal_{i}(end_effector, keypoints):\n    """Fails loudly."""\n    assert False, "a" * (3 * 10**7)\n'
        "    return 0.0\n\n" for i in range(3)),
    "200-hanging": "".join(
        f"def goal_{i}(end_effector, keypoints):\n    while True:\n        pass\n    return 0.0\n\n" for i in range(200)),
    "2000-trivial": "".join(f"def goal_{i}(end_effector, keypoints):\n    return 0.0\n\n" for i in range(2000)),
}

CHILD = r"""
import contextlib, io, json, os, sys, threading, time
from argparse import Namespace
from pathlib import Path


def _kib(pid, key):
    try:
        with open(f"/proc/{pid}/status") as f:
            return next((int(line.split()[1]) for line in f if line.startswith(key + ":")), 0)
    except OSError:
        return 0


def _tree(pid):
    out = [pid]
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [q for c in f.read().split() for q in _tree(int(c))]
    except OSError:
        pass
    return out


peak = [0]
done = threading.Event()


def _sample():  # the resident set of this process and its sandbox workers together, every 5 ms
    while not done.wait(0.005):
        peak[0] = max(peak[0], sum(_kib(q, "VmRSS") for q in _tree(os.getpid())))


threading.Thread(target=_sample, daemon=True).start()
from emboalign_viz.cli.constraints import cmd_constraints
out = {}
for name, path, kp, as_json in json.loads(sys.argv[1]):
    buf = io.StringIO()
    t0 = time.monotonic()
    with contextlib.redirect_stdout(buf):
        rc = cmd_constraints(Namespace(constraints="check", program=Path(path), keypoints=Path(kp), ee=None, json=as_json))
    text = buf.getvalue()
    out[f"{name}{' --json' if as_json else ''}"] = {"s": time.monotonic() - t0, "bytes": len(text.encode()), "rc": rc,
                                                   "head": text[:3000]}
done.set()
# VmHWM is this interpreter's own high-water mark since exec (what a fork from a large parent does not inflate).
out["_peak_kib"] = max(peak[0], _kib(os.getpid(), "VmHWM"))
sys.__stdout__.write(json.dumps(out))
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("reviewers")
    (d / "kp.json").write_text("[[0, 0, 0], [0.1, 0.2, 0.3]]")
    paths = {}
    for name, source in PROGRAMS.items():
        paths[name] = d / f"{name}.py"
        paths[name].write_text(source)
    return d, paths


@pytest.mark.timeout(120)
def test_reviewers_programs_stay_within_the_bounds(files):
    d, paths = files
    jobs = [(name, str(p), str(d / "kp.json"), as_json) for name, p in paths.items() for as_json in (False, True)]
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(jobs)], cwd=REPO, stdout=subprocess.PIPE,
                          timeout=110)
    assert proc.returncode == 0
    got = json.loads(proc.stdout)
    # Measured inside the child: getrusage/wait4's ru_maxrss would count the pages of this (large) test
    # process that the child shares between fork and exec.
    peak_gb = got.pop("_peak_kib") / 2**20
    assert 0.05 < peak_gb < 1.5, f"peak resident {peak_gb:.2f} GB"
    for key, r in got.items():
        assert r["s"] < 30, f"{key}: {r['s']:.1f} s"
        assert r["bytes"] < 256 * 1024, f"{key}: printed {r['bytes']} bytes"
        assert r["rc"] == 1, key  # none of them is ok
    assert "(truncated)" in got["asserts-30MB"]["head"]
    for key in ("200-hanging", "2000-trivial", "200-hanging --json", "2000-trivial --json"):
        assert "ProgramLimits.max_constraints" in got[key]["head"], key
    print({k: (round(v["s"], 2), v["bytes"]) for k, v in got.items()}, f"peak {peak_gb:.3f} GB")


@pytest.mark.timeout(30)
def test_check_json_reports_the_active_layers(files, capsys):
    d, _ = files
    prog = d / "ok.py"
    prog.write_text("def goal_a(end_effector, keypoints):\n    return float(keypoints[1][0]) - 1.0\n")
    rc = cmd_constraints(Namespace(constraints="check", program=prog, keypoints=d / "kp.json", ee=None, json=True))
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and report["ok"]
    layers = report["layers"]
    assert set(layers) == {"ast", "drop", "net_ns", "user_ns", "seccomp", "rlimits"}
    assert all(isinstance(v["active"], bool) and v["detail"] for v in layers.values())
    assert layers["ast"]["active"]


@pytest.mark.timeout(30)
def test_check_text_names_the_layers(files, capsys):
    d, paths = files
    cmd_constraints(Namespace(constraints="check", program=paths["2000-trivial"], keypoints=d / "kp.json", ee=None,
                              json=False))
    text = capsys.readouterr().out
    assert "sandbox layers active: ast" in text and "over the cap of 64" in text
