"""`emboalign-viz import`: a session from a real RGB-D scene on disk (docs/import.md).

`import_scene` is what the command calls and what tests call directly. It validates every input
before anything is written, then creates a session and runs the stages the files answer through the
usual `SessionRecorder`: observation, keypoints (when masks are given), the imported constraint
program, rollouts (when a folder of videos is given), and the stages whose outputs a pipeline wrote
elsewhere: the VLM's answer (constraints), s_vis scores (plausibility), 2D tracks (tracking), 3D tracks
(depth and lifting), each served by an ``import:...`` backend. How the videos were resampled, and where
the rollout videos and depth files live, is stored as ``import/rollouts.json``; the imported stage
outputs are copied into the session (``import/stages.json`` says which, see `_stage_imports`).
`emboalign_viz.app.restore.restore_import_backends` reads both back so that a reopened session
(`trial_from_session`) can run the later stages with no model.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from emboalign_viz.app.restore import (
    ROLLOUTS_JSON,
    SCORES_JSON,
    STAGES_JSON,
    TRACKS2D_NPZ,
    TRACKS3D_NPZ,
    VLM_ANSWER_TXT,
)
from emboalign_viz.cli.common import backend_choice_from_args, print_json
from emboalign_viz.progress import TerminalProgress
from emboalign_viz.runner import SessionRecorder, load_program_file, resolve_store
from emboalign_viz.store import SessionStore
from emboalign_viz.store.atomic import atomic_write
from pipeline.constraints.imported import load_answer
from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.depth.files import FileDepth
from pipeline.depth.imported import load_tracks3d
from pipeline.graph.backends import apply_choice
from pipeline.graph.trial import Trial
from pipeline.keypoints import KeypointConfig, propose_keypoints
from pipeline.observation.files import SceneImportError, depth_points, load_scene
from pipeline.plausibility.imported import load_scores
from pipeline.rollouts.folder import FolderVideos
from pipeline.tracking.import_files import rollout_timings
from pipeline.tracking.imported import load_tracks2d

SCENE_JSON = "import/scene.json"


def cmd_import(args) -> int:
    """Import the scene the flags name, print the summary (exit 1 if a stage the files answer failed)."""
    result = import_scene(rgb=args.rgb, depth=args.depth, intrinsics=args.intrinsics, instruction=args.instruction,
                          depth_format=args.depth_format, size=args.size, extrinsics=args.extrinsics,
                          rollouts=args.rollouts, rollout_depth=args.rollout_depth, masks=args.masks,
                          constraints=args.constraints, store=args.store, frames=args.frames, seed=args.seed,
                          quiet_progress=False, sam_prompts=args.sam, sam_checkpoint=args.sam_checkpoint,
                          backends=backend_choice_from_args(args), tracks2d=args.tracks2d, tracks3d=args.tracks3d,
                          scores=args.scores, vlm_answer=args.vlm_answer)
    sys.stdout.write(format_import(result) + "\n")
    if args.json:
        print_json(result)
    return 1 if result["errors"] else 0


def import_scene(
    *,
    rgb: str | Path,
    depth: str | Path,
    intrinsics: str | Path,
    instruction: str,
    depth_format: str = "png-mm",
    size: str | tuple[int, int] | None = None,
    extrinsics: str | Path | None = None,
    rollouts: str | Path | None = None,
    rollout_depth: str | Path | None = None,
    masks: Sequence[str | Path] = (),
    constraints: str | Path | None = None,
    store: str | Path | None = None,
    frames: int | None = None,
    seed: int = 0,
    quiet_progress: bool = True,
    sam_prompts: str | Path | None = None,
    sam_checkpoint: str | None = None,
    backends=None,
    sam_model=None,
    tracks2d: str | Path | None = None,
    tracks3d: str | Path | None = None,
    scores: str | Path | None = None,
    vlm_answer: str | Path | None = None,
) -> dict[str, Any]:
    """Import a scene into a new session and return the summary that ``--json`` prints.

    Args:
        rgb, depth, intrinsics, extrinsics, masks: the scene's files (formats in `pipeline.observation.files`).
        instruction: the language instruction.
        depth_format: "png-mm" | "npy-m" | "raw-u16-mm"; size: "WxH" for raw depth.
        rollouts: a folder of rollout videos (`FolderVideos`); rollout_depth: their depth files (`FileDepth`).
        constraints: a constraint program (.py) or a ReKep folder.
        store: the session store (default ./sessions or $EMBOALIGN_SESSIONS).
        frames: T, frames per rollout after resampling (default `PipelineConfig.n_frames`).
        seed: the trial's seed.
        sam_prompts: a JSON file of SAM / SAM2 prompts, `[{"name": ..., "box": [u0, v0, u1, v1]} or
            {"name": ..., "points": [[u, v], ...], "labels": [1, ...]}]`: the masks come from SAM
            (`pipeline.observation.sam`) instead of `masks`; sam_checkpoint: its weights (local path / HF cache).
        backends: a `pipeline.graph.backends.BackendChoice` for the later stages, stored in the session.
        sam_model: an already built SAM model (tests).
        tracks2d, tracks3d, scores, vlm_answer: stage outputs a pipeline wrote elsewhere (formats in
            docs/import.md): 2D tracks (tracking), 3D tracks (depth and lifting; they win over
            `rollout_depth`), s_vis per video (plausibility), the VLM's raw answer (constraints, instead of
            `constraints`). Copied into the session; their stages run here from them, with `import:` backends.

    Raises:
        SceneImportError (a ValueError) naming the file, the field and the fix, before any session exists.
    """
    t0 = time.perf_counter()
    scene = load_scene(rgb, depth, intrinsics, instruction, depth_format=depth_format, size=size,
                       extrinsics=extrinsics, masks=masks)
    obs = scene.observation
    H, W = obs.rgb.shape[:2]
    sam_backend = None
    if sam_prompts is not None:
        if masks:
            raise SceneImportError(sam_prompts, "sam prompts", "give either --masks or --sam, not both")
        obs, sam_backend = _sam_masks(obs, Path(sam_prompts), sam_checkpoint, sam_model)

    videos = probes = depth_backend = None
    if rollouts is not None:
        videos = FolderVideos(rollouts)
        probes = videos.probe()
    stems = [Path(p["file"]).stem for p in probes] if probes else None
    if rollout_depth is not None:
        if videos is None:
            raise SceneImportError(rollout_depth, "rollout depth",
                                   "depth files without --rollouts: give the videos too")
        depth_backend = FileDepth(rollout_depth, order=_depth_order(Path(rollout_depth), stems))
        for i in range(len(probes)):
            depth_backend.probe(i)  # opens each entry: its shape and readability, nothing resampled
    program = None
    if constraints is not None:
        if not Path(constraints).exists():
            raise SceneImportError(constraints, "constraints",
                                   "no such file or folder (a .py program or a ReKep folder)")
        program = load_program_file(Path(constraints))
        if vlm_answer is not None:
            raise SceneImportError(vlm_answer, "vlm answer", "give either --constraints or --vlm-answer, not both")

    defaults = PipelineConfig()
    cfg = PipelineConfig(seed=int(seed), width=int(W), height=int(H),
                         n_rollouts=len(probes) if probes else defaults.n_rollouts,
                         n_frames=int(frames) if frames is not None else defaults.n_frames)
    cfg.validate()
    imported = _stage_imports(obs, probes, cfg, tracks2d=tracks2d, tracks3d=tracks3d, scores=scores,
                              vlm_answer=vlm_answer, rollout_depth=rollout_depth)

    store_obj = SessionStore(resolve_store(None if store is None else Path(store)))
    session = store_obj.create(cfg, obs.instruction, tags=("imported",), task=None)
    if scene.camera_framed:
        session.set_camera_framed(True)
    own = {k: v for k, v in (("video", videos), ("depth", depth_backend)) if v is not None}
    own.update(imported.backends)  # what the files answer: the choices of these stages are not used
    if backends is not None:
        backends = replace(backends, **{_CHOICE[k]: "embedded" for k in own if k in _CHOICE})
    if backends is not None and not backends.is_embedded:
        session.set_backends(backends.to_dict())
    _save_imports(session, imported)
    session.save_json(SCENE_JSON, {
        "rgb": str(Path(rgb).resolve()), "depth": str(Path(depth).resolve()), "depth_format": depth_format,
        "intrinsics": str(Path(intrinsics).resolve()),
        "extrinsics": None if extrinsics is None else str(Path(extrinsics).resolve()),
        "camera_framed": scene.camera_framed, "masks": [str(Path(m).resolve()) for m in masks],
        "instance_names": {str(k): v for k, v in obs.instance_names.items()},
        "constraints": None if constraints is None else str(Path(constraints).resolve()),
        "sam_prompts": None if sam_prompts is None else str(Path(sam_prompts).resolve()),
        "masks_backend": sam_backend or ("files" if masks else None),
    })

    progress = TerminalProgress(quiet=quiet_progress)
    trial = Trial(cfg, observation=obs)
    if backends is not None and not backends.is_embedded:
        apply_choice(trial, backends)
    trial.backends = replace(trial.backends, **own)
    trial.on_record = SessionRecorder(trial, session, None, None if quiet_progress else progress)
    errors: list[str] = []
    try:
        if program is not None:
            source, meta = program
            trial.set_program(source, origin="import", backend=f"file:{Path(constraints).name}", metadata=meta)
        todo = (["observation"] + (["keypoints"] if obs.instance_names else [])
                + (["constraints"] if vlm_answer is not None else []) + (["rollouts"] if videos else [])
                + [s for s in ("plausibility", "tracking") if s in imported.records]
                + (["depth"] if "depth" in imported.records or ("tracking" in imported.records and depth_backend)
                   else []))
        for stage in todo:
            progress.begin(stage)
            rec = trial.run_stage(stage, StageContext(on_progress=progress))
            if rec.state != "done":
                errors.append(f"{stage}: {rec.state}: {rec.error or rec.note}")
        if videos is not None and videos.last_resampling is not None:
            session.save_json(ROLLOUTS_JSON, {
                **videos.last_resampling,
                "depth_folder": None if depth_backend is None else str(Path(rollout_depth).resolve()),
                "depth_order": None if depth_backend is None else depth_backend.order,
            })
    finally:
        trial.close()

    pts = depth_points(obs)
    valid = obs.depth[obs.depth > 0]
    kp = trial.outputs.get("keypoints")
    rs = trial.outputs.get("rollouts")
    prog = trial.program
    return {
        "session": str(session.path),
        "session_id": session.session_id,
        "width": int(W),
        "height": int(H),
        "points": int(pts.shape[0]),
        "depth_median_m": round(float(np.median(valid)), 6),
        "depth_format": depth_format,
        "camera_framed": bool(scene.camera_framed),
        "masks": len(obs.instance_names),
        "objects": dict(sorted(obs.instance_names.items())),
        "keypoints": 0 if kp is None else int(kp.count),
        "constraints": None if prog is None else int(prog.version),
        "rollouts": 0 if rs is None else int(rs.count),
        "frames": int(cfg.n_frames),
        "resampling": ROLLOUTS_JSON if videos is not None else None,
        "backends": {s: r.backend for s, r in trial.records.items() if r.backend},
        "imported": {s: r["backend"] for s, r in imported.records.items()},
        "notes": list(imported.notes),
        "stages": {s: trial.state(s) for s in trial.records},
        "errors": errors,
        "wall_s": round(time.perf_counter() - t0, 3),
    }


# The `BackendChoice` field of each `Backends` field an import can fill.
_CHOICE = {"video": "video", "depth": "depth", "tracker": "tracking", "plausibility": "plausibility", "vlm": "vlm"}


@dataclass(frozen=True)
class _Imported:
    """The stage outputs a pipeline wrote elsewhere, validated: their backends and what the session keeps."""

    backends: dict[str, Any] = field(default_factory=dict)  # `Backends` field -> the import:... backend
    records: dict[str, dict] = field(default_factory=dict)  # stage -> its entry of import/stages.json
    files: dict[str, Any] = field(default_factory=dict)  # session path -> arrays (.npz), text or JSON
    notes: tuple[str, ...] = ()


def _stage_imports(obs, probes, cfg: PipelineConfig, *, tracks2d, tracks3d, scores, vlm_answer,
                   rollout_depth) -> _Imported:
    """Read and validate the imported stage outputs against the videos (N, T) and the keypoints (K).

    The keypoints are proposed here as the keypoints stage will propose them (the same function on the
    same observation), so that the tracks are checked before any session exists.
    """
    out = _Imported()
    given = [(f, v) for f, v in (("vlm answer", vlm_answer), ("2d tracks", tracks2d), ("3d tracks", tracks3d),
                                 ("scores", scores)) if v is not None]
    if not given:
        return out
    needs_masks = [(f, v) for f, v in given if f != "scores"]
    if needs_masks and not obs.instance_names:
        f, v = needs_masks[0]
        raise SceneImportError(v, f, "it refers to the keypoints, which are proposed on the object masks: give "
                               "--masks or --sam")
    if vlm_answer is not None:
        answer = load_answer(vlm_answer)
        out.backends["vlm"] = answer
        out.records["constraints"] = {"backend": answer.name, "file": VLM_ANSWER_TXT, "source": answer.file}
        out.files[VLM_ANSWER_TXT] = answer.raw_answer
    per_video = [(f, v) for f, v in given if f != "vlm answer"]
    if not per_video:
        return out
    if probes is None:
        f, v = per_video[0]
        raise SceneImportError(v, f, "one per rollout video, but there are none: give --rollouts DIR too")
    names = [Path(p["file"]).stem for p in probes]
    if scores is not None:
        b = load_scores(scores, names)
        out.backends["plausibility"] = b
        out.records["plausibility"] = {"backend": b.name, "file": SCORES_JSON, "source": str(Path(scores).resolve())}
        out.files[SCORES_JSON] = {"s_vis": [float(x) for x in b.s_vis], "names": names}
    if tracks2d is None and tracks3d is None:
        return out
    kp = propose_keypoints(obs, KeypointConfig(), StageContext())
    timings = rollout_timings(probes, cfg.n_frames, (cfg.width, cfg.height))
    notes: list[str] = []
    if tracks2d is not None:
        b2, info = load_tracks2d(tracks2d, timings, kp.uv, (cfg.width, cfg.height))
        out.backends["tracker"] = b2
        out.records["tracking"] = {"backend": b2.name, "file": TRACKS2D_NPZ, "source": str(Path(tracks2d).resolve()),
                                   **info}
        out.files[TRACKS2D_NPZ] = b2.arrays()
    if tracks3d is not None:
        b3, info = load_tracks3d(tracks3d, timings, kp.xyz, kp.uv)
        out.backends["depth"] = b3
        src = str(Path(tracks3d).resolve())
        out.records["depth"] = {"backend": b3.name, "file": TRACKS3D_NPZ, "source": src, **info}
        out.files[TRACKS3D_NPZ] = b3.arrays()
        if tracks2d is None:
            out.backends["tracker"] = b3
            out.records["tracking"] = {"backend": b3.name, "file": TRACKS3D_NPZ, "source": src,
                                       "projected": True}
            notes.append("tracking: the 3D tracks projected into the observation camera")
        if rollout_depth is not None:
            notes.append("depth: --rollout-depth is not used for lifting: the imported 3D tracks are the lifted "
                         "tracks (3D tracks win)")
    return replace(out, notes=tuple(notes))


def _save_imports(session, imported: _Imported) -> None:
    """Copy the imported stage outputs into the session (atomic writes) and list them in import/stages.json."""
    if not imported.records:
        return
    for rel, value in imported.files.items():
        path = session.path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(value, str):
            session.save_text(rel, value)
        elif rel.endswith(".npz"):
            atomic_write(path, lambda f, v=value: np.savez_compressed(f, **v))
        else:
            session.save_json(rel, value)
    session.save_json(STAGES_JSON, {"stages": imported.records, "notes": list(imported.notes)})


def _depth_order(folder: Path, stems: list[str] | None) -> list[str] | None:
    """Match depth entries to videos by name when every video has a same-named entry, else by order."""
    if not stems or not folder.is_dir():
        return None
    names = {p.stem for p in folder.iterdir()} | {p.name for p in folder.iterdir()}
    return list(stems) if all(s in names for s in stems) else None


def format_import(result: dict[str, Any]) -> str:
    """The human-readable end of `emboalign-viz import`."""
    framed = " (camera-framed: no extrinsics, not dispatchable until calibrated)" if result["camera_framed"] else ""
    objects = f": {', '.join(result['objects'].values())}" if result["objects"] else ""
    lines = ["", f"session   {result['session']}",
             f"scene     {result['width']}x{result['height']}, {result['points']} depth points, "
             f"median depth {result['depth_median_m']:.3f} m{framed}",
             f"masks     {result['masks']} objects{objects}",
             f"keypoints {result['keypoints']}",
             f"program   {'none' if result['constraints'] is None else 'version ' + str(result['constraints'])}",
             f"rollouts  {result['rollouts']}" + (f" x {result['frames']} frames (resampling in "
                                                  f"{result['resampling']})" if result["rollouts"] else "")]
    for stage, backend in result.get("imported", {}).items():
        lines.append(f"imported  {stage}: {backend}")
    for note in result.get("notes", ()):
        lines.append(f"note      {note}")
    for e in result["errors"]:
        lines.append(f"error     {e}")
    return "\n".join(lines)


def _sam_masks(obs, prompts_file: Path, checkpoint: str | None, model=None):
    """The observation with instance masks from SAM / SAM2 prompted as the JSON file says."""
    from pipeline.observation.sam import MaskPrompt, SamSegmenter, SegmentationConfig  # heavy: loads torch

    try:
        items = json.loads(prompts_file.read_text())
    except (OSError, ValueError) as e:
        raise SceneImportError(prompts_file, "sam prompts", f"unreadable JSON ({e})")
    if not isinstance(items, list) or not items:
        raise SceneImportError(prompts_file, "sam prompts", "expected a non-empty list of {name, box | points}")
    prompts = []
    for k, it in enumerate(items):
        if not isinstance(it, dict) or not isinstance(it.get("name"), str) or not ("box" in it or "points" in it):
            raise SceneImportError(prompts_file, f"[{k}]", 'expected {"name": str, "box": [u0,v0,u1,v1]} '
                                                            'or {"name": str, "points": [[u, v], ...]}')
        try:
            prompts.append(MaskPrompt(
                name=it["name"], box=tuple(float(x) for x in it["box"]) if it.get("box") is not None else None,
                points=tuple((float(u), float(v)) for u, v in it.get("points", ())),
                labels=tuple(int(x) for x in it.get("labels", ()))))
        except (TypeError, ValueError) as e:
            raise SceneImportError(prompts_file, f"[{k}]", f"numbers expected ({e})")
    cfg = SegmentationConfig(**({"checkpoint": checkpoint} if checkpoint else {}))
    try:
        seg = SamSegmenter(cfg, model=model).segment(obs.rgb, prompts)
    except ValueError as e:
        raise SceneImportError(prompts_file, "sam prompts", str(e))
    names = {int(i): str(n) for i, n in seg.instance_names.items()}
    return replace(obs, instance_masks=seg.instance_masks, instance_names=names), seg.backend
