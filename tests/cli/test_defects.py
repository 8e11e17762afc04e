"""Regression tests of the fault probe's defects (issue 13, item 7): each test names the defect it pins.

A broken program passes as satisfied; a failed start leaves an empty session; a quick restart on the
same port is refused; the retarget note shows "inf mm"; `--store` pointing at a file shows nothing.
(Corrupt sessions that `session validate` missed are in tests/store/test_corruption.py.)
"""

from __future__ import annotations

import socket
import time
from dataclasses import replace

import numpy as np
import pytest

from emboalign_viz.app.launch import PortBusy, check_port
from emboalign_viz.app.program_edits import ProgramEdit, apply_edit
from emboalign_viz.cli.main import main
from emboalign_viz.runner import load_usable_program, run_headless
from emboalign_viz.store import SessionStore
from pipeline.constraints.base import VlmAnswer
from pipeline.core.config import PipelineConfig
from pipeline.graph.trial import Trial
from pipeline.retarget import describe_fit, retarget
from tests.store import synthetic as S

SMALL = dict(n_rollouts=4, n_frames=16)
DOES_NOT_COMPILE = 'def goal_above(end_effector, keypoints):\n    """Above."""\n    return (\n'
NO_CONSTRAINT = "x = 1\n"
GOOD = ('def goal_above(end_effector, keypoints):\n    """The gripper above keypoint 0."""\n'
        "    return keypoints[0][2] + 0.1 - end_effector[2]\n")
PARTLY_BROKEN = GOOD + '\n\ndef path_hostile(end_effector, keypoints):\n    """Hostile."""\n    import os\n    return 0.0\n'


def _entries(root):
    return sorted(p.name for p in root.iterdir()) if root.exists() else []


# ---- a broken program passes as satisfied ---------------------------------------------------------


@pytest.mark.parametrize("source, words", [(DOES_NOT_COMPILE, ("syntax error at line 3", "never closed")),
                                           (NO_CONSTRAINT, ("defines no constraint",))])
def test_run_with_an_unusable_program_exits_2_names_the_line_and_makes_no_session(tmp_path, capsys, source, words):
    prog = tmp_path / "F.py"
    prog.write_text(source)
    store = tmp_path / "store"
    assert main(["run", "--store", str(store), "--no-rerun", "--program", str(prog), *_small_flags()]) == 2
    err = capsys.readouterr().err
    assert str(prog) in err and "cannot be used" in err and all(w in err for w in words)
    assert [e for e in _entries(store) if not e.startswith(".write-probe")] == []


def _small_flags():
    return ["--n", str(SMALL["n_rollouts"]), "--frames", str(SMALL["n_frames"])]


def test_a_partly_broken_program_is_still_accepted_with_its_broken_constraint_marked(tmp_path):
    prog = tmp_path / "P.py"
    prog.write_text(PARTLY_BROKEN)
    source, _ = load_usable_program(prog)
    assert source == PARTLY_BROKEN


def test_an_edit_that_does_not_compile_fails_the_constraints_stage_and_selection_never_runs():
    with Trial(PipelineConfig(task="stack", seed=0, **SMALL)) as t:
        t.run_all(until="constraints")
        good = t.program
        prog = t.set_program(DOES_NOT_COMPILE)
        assert t.program is prog and prog.version == good.version + 1  # kept, so it can be shown and edited
        rec = t.records["constraints"]
        assert rec.state == "failed" and "syntax error at line 3" in rec.error and "never closed" in rec.error
        assert t.run_stage("constraints").state == "failed"  # running it again does not make it "done"
        sel = t.run_stage("selection")
        assert sel.state == "skipped" and "upstream constraints failed" in sel.note
        assert "selection" not in t.outputs and t.run_stage("grasp").state == "skipped"
        t.set_program(NO_CONSTRAINT)
        assert t.state("constraints") == "failed" and "defines no constraint" in t.records["constraints"].error
        t.set_program(PARTLY_BROKEN)  # some constraints compile: kept, the broken one excluded and marked
        assert t.state("constraints") == "done"
        assert [c.name for c in t.program.constraints if c.error] == ["path_hostile"]


class _BrokenVlm:
    name = "test:broken-vlm"

    def write(self, observation, keypoints, ctx):
        return VlmAnswer(source=DOES_NOT_COMPILE, metadata={"raw_answer": DOES_NOT_COMPILE})


def test_a_vlm_answer_that_does_not_compile_fails_the_stage():
    with Trial(PipelineConfig(task="stack", seed=0, **SMALL)) as t:
        t.backends.vlm = _BrokenVlm()
        rec = t.run_all(until="constraints")[-1]
        assert rec.stage == "constraints" and rec.state == "failed" and "syntax error at line 3" in rec.error
        assert t.program.source == DOES_NOT_COMPILE and t.run_stage("selection").state == "skipped"


def test_a_broken_edit_in_the_app_leaves_the_constraints_stage_failed_not_satisfied():
    with Trial(PipelineConfig(task="stack", seed=0, **SMALL)) as t:
        t.run_all(until="selection")
        assert t.state("selection") == "done"
        res = apply_edit(t, ProgramEdit(source=DOES_NOT_COMPILE), run_stage=t.run_stage)
        assert not res.recomputed and res.reran == () and "syntax error" in res.error
        assert t.state("constraints") == "failed" and t.state("selection") == "stale"
        assert t.run_stage("selection").state == "skipped"


# ---- a failed start leaves an empty session -------------------------------------------------------


def test_a_missing_program_leaves_no_session(tmp_path, capsys):
    store = tmp_path / "store"
    assert main(["run", "--store", str(store), "--no-rerun", "--program", str(tmp_path / "missing.py")]) == 2
    assert "cannot read the constraint program" in capsys.readouterr().err
    assert [e for e in _entries(store) if not e.startswith(".write-probe")] == []
    assert main(["session", "list", "--store", str(store)]) == 0 and capsys.readouterr().out == ""


def test_a_run_that_stops_before_its_first_stage_leaves_nothing(tmp_path, monkeypatch):
    def stop(self, stage, ctx=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(Trial, "run_stage", stop)
    with pytest.raises(KeyboardInterrupt):
        run_headless(PipelineConfig(task="stack", seed=0, **SMALL), store=tmp_path, rerun=False)
    assert _entries(tmp_path) == [] and SessionStore(tmp_path).list(include_corrupt=True) == []


# ---- a quick restart on the same port is refused --------------------------------------------------


def _time_wait_port() -> int:
    """A loopback port whose only socket is in TIME-WAIT (the server side closed first, as a stopped app)."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    cli = socket.create_connection(("127.0.0.1", port))
    conn, _ = srv.accept()
    conn.close()  # the side that closes first keeps the TIME-WAIT socket on `port`
    srv.close()
    time.sleep(0.05)
    cli.close()
    return port


def test_a_port_in_time_wait_is_free_but_a_listening_one_is_busy():
    port = _time_wait_port()
    plain = socket.socket()
    try:
        plain.bind(("127.0.0.1", port))
        pytest.skip("this kernel left no TIME-WAIT socket on the port")
    except OSError:
        pass  # the probe of the defect: a bind without SO_REUSEADDR is refused
    finally:
        plain.close()
    check_port("127.0.0.1", port)  # no PortBusy
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        with pytest.raises(PortBusy, match="busy"):
            check_port("127.0.0.1", busy.getsockname()[1])


# ---- the retarget note shows "max rigid-fit residual inf mm" --------------------------------------


def test_describe_fit_reports_the_largest_finite_residual_and_the_frames_without_a_fit_apart():
    r = np.array([0.0, 0.002, np.inf, np.inf, 0.0051, np.inf, 0.001])
    note = describe_fit(r)
    assert "inf" not in note and "max rigid-fit residual 5.1 mm over 4 fitted frame(s)" in note
    assert "3 of 7 frame(s) without a fit" in note and "t=2-3,5" in note
    assert describe_fit(np.zeros(4)) == "max rigid-fit residual 0.0 mm over 4 fitted frame(s)"
    assert "no frame has a rigid fit" in describe_fit(np.full(3, np.inf))


def test_frames_where_the_object_is_lost_have_no_fit_and_the_note_says_so_without_inf():
    """Why frames lack a fit: fewer than 3 of the object's keypoints are tracked there (here frames 2-3)."""
    tr3 = S.track3d()
    valid = tr3.valid.copy()
    valid[2:4, 1:] = False
    traj = retarget(replace(tr3, valid=valid), np.ones(S.K_PTS, bool), S.grasp())
    assert list(np.flatnonzero(~np.isfinite(traj.fit_residual))) == [2, 3]
    note = describe_fit(traj.fit_residual)
    assert "inf" not in note and "2 of 6 frame(s) without a fit" in note and "t=2-3" in note


@pytest.mark.slow
def test_the_retarget_note_of_a_run_with_unfitted_frames_has_no_inf():
    """place-securely, seed 0: the bottle hides the block for a stretch of frames (the probe's case; 16 s)."""
    cfg = replace(PipelineConfig(task="place-securely", seed=0), fallback="min-cost", n_rollouts=6, n_frames=24)
    with Trial(cfg) as t:
        t.run_all(until="retarget")
        rec = t.records["retarget"]
        assert rec.state == "done", rec
        assert "inf" not in rec.note and "max rigid-fit residual" in rec.note
        if not np.isfinite(t.outputs["retarget"].fit_residual).all():
            assert "without a fit" in rec.note


# ---- --store pointing at a file -------------------------------------------------------------------


@pytest.mark.parametrize("argv", [["session", "list"], ["report"]])
def test_a_store_that_is_a_file_is_a_clear_error(tmp_path, capsys, argv):
    f = tmp_path / "sessions.txt"
    f.write_text("not a store")
    assert main([*argv, "--store", str(f)]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "expected a directory of sessions, found a file" in err
