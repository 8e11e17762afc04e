"""Reopening a stored session: its Trial rebuilt from disk, which outputs are stale, where its camera is.

`trial_from_session` is what `emboalign-viz open`, the app's session picker and `emboalign-viz dispatch`
rebuild a session with. It only reads the session; nothing here writes to it.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Collection

import numpy as np

from emboalign_viz.store.schema import SessionError
from pipeline.constraints.imported import NAME as ANSWER_BACKEND
from pipeline.constraints.imported import ImportedAnswer
from pipeline.core.geometry import invert_pose
from pipeline.core.types import STAGES
from pipeline.depth.files import FileDepth
from pipeline.depth.imported import NAME as TRACKS3D_BACKEND
from pipeline.depth.imported import ImportedTracks3D
from pipeline.graph import UPSTREAM, StageRecord, Trial
from pipeline.graph import fingerprint_of as _fingerprint
from pipeline.graph.backends import BackendChoice, apply_choice, restore_former_embedded
from pipeline.plausibility.imported import NAME as SCORES_BACKEND
from pipeline.plausibility.imported import ImportedScores
from pipeline.rollouts.folder import FolderVideos
from pipeline.tracking.imported import NAME as TRACKS2D_BACKEND
from pipeline.tracking.imported import ImportedTracks2D

# Where `emboalign-viz import` stores how the rollout videos were resampled and where they and their
# depth files live; an imported session's later stages read them back from there.
ROLLOUTS_JSON = "import/rollouts.json"
# The stage outputs `emboalign-viz import` copied into the session (2D / 3D tracks, s_vis scores, the VLM's
# answer) and the list of them, each stage with its import:... backend (docs/import.md).
STAGES_JSON = "import/stages.json"
TRACKS2D_NPZ = "import/tracks2d.npz"
TRACKS3D_NPZ = "import/tracks3d.npz"
SCORES_JSON = "import/scores.json"
VLM_ANSWER_TXT = "import/vlm_answer.txt"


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
    trial.camera_framed = world is None and bool(session.manifest.get("camera_framed", False))
    if session.backends:  # the backends the session was run with (loaded when a stage needs them)
        try:
            apply_choice(trial, BackendChoice.from_dict(session.backends))
        except ValueError as e:
            raise SessionError(str(session.path / "manifest.json"), "backends", str(e)) from None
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
    """Load every stage's latest done output into `trial`, in stage order, when every stage it reads
    (`UPSTREAM`) was loaded: rollouts come back without a program, since they do not read one."""
    stale = stale_in_session(session)
    loaded: set[str] = set()
    for stage in STAGES:
        latest = session.latest_record(stage)
        done = session.latest_record(stage, "done")
        if latest is None or any(u not in loaded for u in UPSTREAM[stage]):
            continue
        if latest.state == "failed" and (done is None or latest.version > done.version):
            trial.records[stage] = StageRecord(
                stage=stage, state="failed", backend=latest.backend, params=dict(latest.params),
                fingerprint=trial.fingerprint(stage), duration_s=latest.duration_s, version=latest.version,
                error=latest.error, note=latest.note)
            continue
        if done is None:
            continue
        try:
            output = session.load_output(stage, done.version)
        except SessionError as e:
            trial.records[stage] = StageRecord(
                stage=stage, state="failed", backend=done.backend, params=dict(done.params),
                fingerprint=trial.fingerprint(stage), duration_s=0.0, version=done.version,
                error=f"stored output unreadable: {e}")
            continue
        programs = None
        if stage == "constraints":
            programs = [output if r.version == done.version else session.load_output(stage, r.version)
                        for r in session.records("constraints") if r.state == "done"]
        rec = trial.restore(stage, output, backend=done.backend, version=done.version, duration_s=done.duration_s,
                            params=dict(done.params),
                            note=(done.note + "; " if done.note else "") + "loaded from the session", programs=programs)
        loaded.add(stage)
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


def restore_import_backends(session, trial: Trial, *, skip: Collection[str] = ()) -> bool:
    """Re-create an imported session's backends on a rebuilt trial; False if it has none.

    The videos and depth files from ``import/rollouts.json`` (`FolderVideos`, `FileDepth`), then the
    stage outputs listed in ``import/stages.json`` from the copies the session keeps: 2D tracks
    (`ImportedTracks2D`), 3D tracks (`ImportedTracks3D`, also the tracker when no 2D tracks were given),
    scores (`ImportedScores`), the VLM's answer (`ImportedAnswer`). Their names are the ones the stages
    ran with, so the stored outputs stay current (not stale) and the later stages run with no model.
    `skip` names the stages (`BackendChoice` fields: "video", "depth", "tracking", "plausibility",
    "vlm") whose backend is left as the trial has it (another backend was chosen for them).
    """
    found = False
    if (session.path / ROLLOUTS_JSON).is_file():
        data = session.load_json(ROLLOUTS_JSON)
        if "video" not in skip:
            trial.backends.video = FolderVideos(data["folder"])
        if data.get("depth_folder") and "depth" not in skip:
            trial.backends.depth = FileDepth(data["depth_folder"], order=data.get("depth_order"))
        found = True
    if not (session.path / STAGES_JSON).is_file():
        return found
    stages = session.load_json(STAGES_JSON).get("stages", {})
    loaded: dict[str, Any] = {}

    def arrays(rel: str) -> dict[str, np.ndarray]:
        try:
            with np.load(session.path / rel, allow_pickle=False) as z:
                return {k: np.asarray(z[k]) for k in z.files}
        except (OSError, ValueError, EOFError) as e:
            raise SessionError(str(session.path / rel), "(file)", f"imported arrays unreadable: {e}") from None

    def backend(entry: dict) -> Any:
        name, rel = entry.get("backend"), entry.get("file", "")
        if (name, rel) not in loaded:
            try:
                if name == TRACKS2D_BACKEND:
                    loaded[name, rel] = ImportedTracks2D.from_arrays(arrays(rel))
                elif name == TRACKS3D_BACKEND:
                    loaded[name, rel] = ImportedTracks3D.from_arrays(arrays(rel))
                elif name == SCORES_BACKEND:
                    loaded[name, rel] = ImportedScores(s_vis=np.asarray(session.load_json(rel)["s_vis"], np.float64))
                elif name == ANSWER_BACKEND:
                    loaded[name, rel] = ImportedAnswer(raw_answer=session.load_text(rel), file=entry.get("source", ""))
                else:
                    raise SessionError(str(session.path / STAGES_JSON), "stages",
                                       f"unknown imported backend {name!r}")
            except (KeyError, ValueError) as e:
                raise SessionError(str(session.path / rel), "(file)", f"imported {name}: {e}") from None
        return loaded[name, rel]

    fields = {"constraints": ("vlm", "vlm"), "plausibility": ("plausibility", "plausibility"),
              "tracking": ("tracking", "tracker"), "depth": ("depth", "depth")}  # stage: (choice, Backends field)
    for stage, entry in stages.items():
        if stage in fields and fields[stage][0] not in skip:
            setattr(trial.backends, fields[stage][1], backend(entry))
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


def scene_name(session) -> str:
    """An imported session's scene name: the manifest's `scene`, else the folder of its RGB image."""
    name = session.manifest.get("scene")
    if name:
        return str(name)
    try:
        rgb = session.load_json("import/scene.json").get("rgb")
    except SessionError:  # no import record (an older or hand-made session)
        rgb = None
    return (Path(rgb).parent.name or Path(rgb).stem) if rgb else "imported scene"


def session_base(session, trial, setup, T_base_cam=None) -> tuple[Any, bool, str]:
    """(T_world_base, calibrated, why) for dispatching `session` with `setup` (a `pipeline.robot.setup.RobotSetup`).

    A camera-framed session's world is its camera, so a base pose given for it (`T_base_cam` from
    `calibrate`, or the setup's base) is its calibration; any other session keeps its own calibration
    state and takes the setup's base as is.
    """
    framed = bool(session.manifest.get("camera_framed", False)) and trial.world is None
    if T_base_cam is not None:
        if not framed:
            raise ValueError(f"{session.path}: --T-base-cam is for a camera-framed session; this one already has "
                             "extrinsics (give the robot base with --T-world-base if it is not the world origin)")
        return invert_pose(T_base_cam), True, "camera-framed session placed by T_base_cam (calibrate's output)"
    if framed and setup.base_given:
        return setup.T_world_base, True, f"camera-framed session placed by the base pose ({setup.source})"
    calibrated = session_calibrated(session, trial)
    return setup.T_world_base, calibrated, "session extrinsics" if calibrated else "none"
