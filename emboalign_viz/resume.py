"""Continuing a stored session headless: `emboalign-viz run --session DIR`.

Any session, imported or embedded, is rebuilt from disk (`trial_from_session`) and run on from its
first stale or pending stage; what is up to date is reused. A new program (`--program`), a new grasp
keypoint (`--grasp-keypoint`) or other backends become new versions in the session, like the app's
edits. `continue_session` is what the command calls and what tests call; its summary has the keys of a
fresh `run` (`runner.summarize`), `stages` included.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from emboalign_viz.app.restore import restore_import_backends, trial_from_session
from emboalign_viz.progress import TerminalProgress
from emboalign_viz.runner import SessionRecorder, load_usable_program, summarize
from emboalign_viz.store import Session, SessionError
from pipeline.constraints.constants import with_constant
from pipeline.core.context import StageContext
from pipeline.core.types import STAGES
from pipeline.execute import is_judged
from pipeline.graph.backends import BackendChoice, apply_choice


class ContinueError(ValueError):
    """A flag of `run --session` that cannot apply to this session (said with the flag and the fix)."""


def _merged_choice(session: Session, backends: BackendChoice | None) -> BackendChoice | None:
    """The session's stored backend choice with the stages `backends` names (non-embedded) replaced."""
    if backends is None or backends.is_embedded:
        return None
    stored = BackendChoice.from_dict(session.backends) if session.backends else BackendChoice()
    new = backends.to_dict()
    merged = {k: (v if v != "embedded" else stored.to_dict()[k]) for k, v in new.items() if k != "device"}
    merged["device"] = new.get("device") or stored.device
    return BackendChoice(**merged).validate()


def _set_grasp_keypoint(trial, index: int) -> None:
    """A new program version whose grasp keypoint is `index` (in the source and in its metadata)."""
    prog = trial.program
    if prog is None:
        raise ContinueError("--grasp-keypoint: the session has no constraint program yet; give one with --program")
    kp = trial.outputs.get("keypoints")
    n = 0 if kp is None else kp.count
    if not 0 <= index < n:
        raise ContinueError(f"--grasp-keypoint {index}: expected a keypoint index 0..{n - 1} "
                            f"(the session has {n} keypoints)" if n else
                            f"--grasp-keypoint {index}: the session has no keypoints yet")
    try:
        source = with_constant(prog.source, "grasp_keypoint", int(index))
    except ValueError as e:
        raise ContinueError(f"--grasp-keypoint: {e}") from None
    meta = {**trial.vlm_metadata, "grasp_keypoint": int(index)}
    if meta.get("grasp_keypoints"):
        meta["grasp_keypoints"] = [int(index)] + list(meta["grasp_keypoints"])[1:]
    origin = "import" if prog.origin == "import" else "edit"
    trial.set_program(source, origin=origin, backend="user", metadata=meta)


def _open_recording(session: Session):
    """recording.rrd when the session has none yet, else a new recording-run-*.rrd beside it (same id)."""
    from emboalign_viz import rerun_log  # heavy: rerun loads only when a recording is written

    primary = session.manifest.get("recording") is None
    name = "recording.rrd" if primary else f"recording-run-{time.strftime('%Y%m%d-%H%M%S')}.rrd"
    return rerun_log.open_recording(session.path / name, session.session_id), primary


def continue_session(
    path: str | Path,
    *,
    program: str | Path | None = None,
    grasp_keypoint: int | None = None,
    backends: BackendChoice | None = None,
    robot_sim: Any = False,
    rerun: bool = True,
    quiet_progress: bool = True,
    config_edits: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run a stored session on from its first stale or pending stage and return the run summary.

    Args:
        path: the session directory.
        program: a constraint program (.py) or ReKep folder: a new program version.
        grasp_keypoint: the keypoint the gripper grasps: a new program version naming it.
        backends: backends for the later stages (non-embedded names replace the stored ones; stored).
        robot_sim: True (or a `DispatchConfig` with other limits): an imported scene's execute stage also
            streams the plan to a simulated controller.
        rerun: log the stages that run to a Rerun recording in the session.
        quiet_progress: no progress on stderr.
        config_edits: parameters to change first (eps, lam, fallback, scope_mode, lift_all, use_diagnostics);
            stored in the session; the stages they feed go stale.

    Raises:
        SessionError: not a readable session. ContinueError / ValueError: a flag that cannot apply.
    """
    t0 = time.perf_counter()
    session = Session.load(Path(path))
    if program is not None:  # a program that cannot be used is refused before the session changes
        try:
            loaded_program = load_usable_program(Path(program))
        except ValueError as e:
            raise ContinueError(str(e).replace("; no session was made", "; the session was not changed")) from None
    choice = _merged_choice(session, backends)
    trial = trial_from_session(session)
    rec = None
    try:
        if choice is not None:
            apply_choice(trial, choice)
            if trial.world is None:  # an imported scene keeps its imported backends, except those named now
                named = [f for f in ("video", "depth", "tracking", "plausibility", "vlm")
                         if getattr(backends, f) != "embedded"]
                restore_import_backends(session, trial, skip=named)
            session.set_backends(choice.to_dict())
        if config_edits:
            trial.set_config(**config_edits)
            session.set_config(trial.config)
        if robot_sim:
            if trial.world is not None:
                raise ContinueError("--robot-sim: this is an embedded-tabletop session; its execute stage is the "
                                    "tabletop's own (dispatch it with `emboalign-viz dispatch` instead)")
            trial.robot_sim = robot_sim
        progress = TerminalProgress(quiet=quiet_progress)
        if rerun:
            rec, primary = _open_recording(session)
        recorder = SessionRecorder(trial, session, rec, None if quiet_progress else progress)
        trial.on_record = recorder
        if program is not None:
            source, meta = loaded_program
            trial.set_program(source, origin="import", backend=f"file:{Path(program).name}", metadata=meta)
        if grasp_keypoint is not None:
            _set_grasp_keypoint(trial, int(grasp_keypoint))
        for stage in STAGES:
            progress.begin(stage)
            trial.run_stage(stage, StageContext(on_progress=progress))
            if stage == "rollouts" and trial.sim_private is not None and trial.records["rollouts"].state == "done":
                session.save_eval_only("sim_private", trial.sim_private.to_dict())
        ex = trial.outputs.get("execute")
        rec_ex = trial.records.get("execute")
        if ex is not None and rec_ex is not None and rec_ex.state == "done" and is_judged(ex.verdict):
            session.add_verdict(ex.verdict)
        if rec is not None:
            from emboalign_viz import rerun_log  # heavy: rerun loads only when a recording is written

            rerun_log.close_recording(rec)
            rec = None
            if primary:
                session.set_recording()
        return summarize(trial, session, time.perf_counter() - t0)
    finally:
        if rec is not None:
            from emboalign_viz import rerun_log  # heavy: rerun loads only when a recording is written

            rerun_log.close_recording(rec)
        trial.close()


__all__ = ["ContinueError", "SessionError", "continue_session"]
