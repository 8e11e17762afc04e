"""Reopening a stored session: its Trial rebuilt from disk, which outputs are stale, where its camera is.

`trial_from_session` is what `emboalign-viz open`, the app's session picker and `emboalign-viz dispatch`
rebuild a session with. It only reads the session; nothing here writes to it.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from emboalign_viz.store.schema import SessionError
from pipeline.core.types import STAGES
from pipeline.depth.files import FileDepth
from pipeline.graph import UPSTREAM, StageRecord, Trial
from pipeline.graph import fingerprint_of as _fingerprint
from pipeline.graph.backends import BackendChoice, apply_choice, restore_former_embedded
from pipeline.rollouts.folder import FolderVideos

# Where `emboalign-viz import` stores how the rollout videos were resampled and where they and their
# depth files live; an imported session's later stages read them back from there.
ROLLOUTS_JSON = "import/rollouts.json"


def trial_from_session(session, *, sandbox: Any = None) -> Trial:
    """Rebuild a Trial from a stored session: the latest done output of every stage, as "done".

    A stage whose newest record failed shows as failed (with its error); a stage that never ran, or
    whose upstream is not done, shows as not run. Records are synthesised with the fingerprints the
    rebuilt trial computes, so the loaded stages are up to date and "Next step" continues after them.
    On the embedded tabletop the world spec and the simulator's private data come from eval_only/.
    """
    config = session.config
    eval_only = session.manifest.get("eval_only", [])
    world = None
    if "world" in eval_only:
        from pipeline.sim import WorldSpec  # heavy: pipeline.sim loads open3d, needed only for the tabletop

        world = WorldSpec.from_dict(session.load_eval_only("world"))
    observation = None
    if world is None and session.latest_record("observation", "done") is not None:
        observation = session.load_output("observation")
    trial = Trial(config, world=world, observation=observation, sandbox=sandbox)
    if session.backends:  # the backends the session was run with (loaded when a stage needs them)
        try:
            apply_choice(trial, BackendChoice.from_dict(session.backends))
        except ValueError as e:
            raise SessionError(f"{session.path / 'manifest.json'}: backends: {e}")
    recorded = {stage: rec.backend for stage in ("plausibility", "tracking")
                if (rec := session.latest_record(stage, "done")) is not None}
    restore_former_embedded(trial, recorded)  # an older session keeps the embedded backends it was run with
    if world is None:  # an imported scene: its rollout videos / depth files backends
        restore_import_backends(session, trial)
    if world is not None and "sim_private" in eval_only:
        from pipeline.sim import SimPrivate  # heavy: pipeline.sim loads open3d, needed only for the tabletop

        trial.sim_private = SimPrivate.from_dict(session.load_eval_only("sim_private"))
    _restore_records(session, trial)
    return trial


def _restore_records(session, trial: Trial) -> None:
    """Load every stage's latest done output into `trial`, in stage order, until one is missing."""
    stale = stale_in_session(session)
    done_so_far = True
    for stage in STAGES:
        latest = session.latest_record(stage)
        done = session.latest_record(stage, "done")
        if latest is None or not done_so_far:
            done_so_far = False
            continue
        if latest.state == "failed" and (done is None or latest.version > done.version):
            trial.records[stage] = StageRecord(
                stage=stage, state="failed", backend=latest.backend, params=dict(latest.params),
                fingerprint=trial.fingerprint(stage), duration_s=latest.duration_s, version=latest.version,
                error=latest.error, note=latest.note)
            done_so_far = False
            continue
        if done is None:
            done_so_far = False
            continue
        try:
            output = session.load_output(stage, done.version)
        except SessionError as e:
            trial.records[stage] = StageRecord(
                stage=stage, state="failed", backend=done.backend, params=dict(done.params),
                fingerprint=trial.fingerprint(stage), duration_s=0.0, version=done.version,
                error=f"stored output unreadable: {e}")
            done_so_far = False
            continue
        programs = None
        if stage == "constraints":
            programs = [output if r.version == done.version else session.load_output(stage, r.version)
                        for r in session.records("constraints") if r.state == "done"]
        rec = trial.restore(stage, output, backend=done.backend, version=done.version, duration_s=done.duration_s,
                            note=(done.note + "; " if done.note else "") + "loaded from the session", programs=programs)
        if stage in stale:
            # Keep the output (it is what was computed) but show it as stale: its inputs changed after it ran.
            trial.records[stage] = replace(rec, fingerprint="stale:" + (done.inputs or ""),
                                           note=rec.note + "; " + stale[stage])


def stale_in_session(session) -> dict[str, str]:
    """Stages whose newest done output was computed from upstream outputs that have since changed.

    Uses only what the session stored: each record keeps the fingerprint of its inputs, which hashes
    the stage's parameters and the fingerprints of its upstream stages at the time it ran. A stage is
    stale when that hash, recomputed over its upstream stages' newest done records, differs, or when an
    upstream stage is stale. Returns {stage: why}. Records without a stored fingerprint are not judged.
    """
    done = {s: session.latest_record(s, "done") for s in STAGES}
    out: dict[str, str] = {}
    for stage in STAGES:
        rec = done[stage]
        if rec is None or not rec.inputs:
            continue
        ups = UPSTREAM[stage]
        bad_up = [u for u in ups if u in out]
        if bad_up:
            out[stage] = f"stale: upstream {bad_up[0]} is stale"
            continue
        if any(done[u] is None or not done[u].inputs for u in ups):
            continue
        payload: dict = {u: done[u].inputs for u in ups}
        if stage == "constraints":  # its fingerprint also hashes the program's own version
            try:
                payload["program_version"] = session.load_output("constraints", rec.version).version
            except Exception:
                continue
        expected = _fingerprint({"stage": stage, "params": dict(rec.params), "up": payload})
        if expected != rec.inputs:
            changed = [u for u in ups if done[u].started > rec.started] or list(ups)
            out[stage] = (f"stale: {changed[0]} changed (version {done[changed[0]].version}) after this ran")
    return out


def restore_import_backends(session, trial: Trial) -> bool:
    """Re-create an imported session's video and depth backends on a rebuilt trial; False if none."""
    if not (session.path / ROLLOUTS_JSON).is_file():
        return False
    data = session.load_json(ROLLOUTS_JSON)
    trial.backends.video = FolderVideos(data["folder"])
    if data.get("depth_folder"):
        trial.backends.depth = FileDepth(data["depth_folder"], order=data.get("depth_order"))
    return True


def session_calibrated(session, trial: Trial) -> bool:
    """Whether the session's camera is placed in the robot's frame.

    The embedded tabletop always is. An imported session is only when its manifest does not mark it
    camera-framed (it was imported without extrinsics) and its camera-to-world transform is not the
    identity (a camera-framed scene's is).
    """
    if trial.world is not None:
        return True
    obs = trial.outputs.get("observation")
    if obs is None or session.manifest.get("camera_framed", False):
        return False
    return not np.allclose(np.asarray(obs.camera.T_world_cam), np.eye(4))
