"""Everything to Rerun: one explicit `rr.RecordingStream` per session, writing ``recording.rrd``.

Each ``log_*`` function takes the stream and plain pipeline dataclasses; the stage graph calls them
after each stage. Static scene data (observation, keypoints, grasp) is logged static; per-frame data
of a rollout or a trajectory is on the ``frame`` timeline, the optimizer's on ``iteration``.
Rollout frames go in as JPEG (`rr.EncodedImage`), never raw pixels, so 16 x 48 frames at 320x240
stay a few MB. Bulk series use ``send_columns``.

Entity tree (the constants below)::

    /world                      RIGHT_HAND_Z_UP (robot base frame)
      /camera                   Transform3D(T_world_cam) + Pinhole(K)
        /rgb /depth /keypoints  encoded RGB, DepthImage (meter=1), Points2D
      /cloud /keypoints         Points3D (back-projected observation, labelled keypoints)
      /grasp                    Transform3D(T_world_grasp); /gripper Boxes3D, /approach Arrows3D, /contacts
      /trajectory/{xi0|xi_opt}  LineStrips3D; /ee per-frame Transform3D + gripper boxes
      /trajectory/iterate       LineStrips3D per optimizer iteration
    /rollouts/{i:02d}           /frames (JPEG per frame), /tracks2d, /keypoints3d, /cost/{name}, /s_vis, /status
    /scores/s_vis               BarChart over rollouts
    /optimizer                  /objective, /fidelity, /cost/{name} on "iteration"
    /selection /verdict         TextDocument (markdown); /decisions TextLog
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline.core import types as t
from pipeline.execute.base import verdict_word

APPLICATION_ID = "emboalign_viz"
FRAME = "frame"  # timeline of rollout and trajectory frames
ITERATION = "iteration"  # timeline of optimizer iterates

WORLD = "/world"
CAMERA = "/world/camera"
CAMERA_RGB = "/world/camera/rgb"
CAMERA_DEPTH = "/world/camera/depth"
CAMERA_KEYPOINTS = "/world/camera/keypoints"
CLOUD = "/world/cloud"
KEYPOINTS = "/world/keypoints"
GRASP = "/world/grasp"
TRAJECTORY = "/world/trajectory"
TRAJECTORY_ITERATE = "/world/trajectory/iterate"
ROLLOUTS = "/rollouts"
SCORES = "/scores/s_vis"
OPTIMIZER = "/optimizer"
SELECTION = "/selection"
VERDICT = "/verdict"
DECISIONS = "/decisions"

MAX_CLOUD_POINTS = 60_000
JPEG_QUALITY = 85
STATUS_COLORS = {"accepted": (40, 180, 60), "rejected": (220, 60, 50), "not-lifted": (150, 150, 150),
                 "fallback": (230, 160, 30)}


def rollout_path(i: int) -> str:
    """Entity of rollout i, e.g. /rollouts/03."""
    return f"{ROLLOUTS}/{int(i):02d}"


def build_blueprint(selected_rollout: int = 0) -> rrb.Blueprint:
    """3D world, the camera and the selected rollout in 2D, cost/optimizer series, the decision log."""
    r = rollout_path(selected_rollout)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=WORLD, name="World"),
            rrb.Vertical(
                rrb.Spatial2DView(origin=CAMERA, name="Camera"),
                rrb.Spatial2DView(origin=r, contents=[f"{r}/frames", f"{r}/tracks2d"],
                                  name=f"Rollout {selected_rollout}"),
            ),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin=f"{r}/cost", name="Constraint values"),
                    rrb.TimeSeriesView(origin=OPTIMIZER, name="Optimizer"),
                    rrb.BarChartView(origin=SCORES, name="s_vis"),
                ),
                rrb.Tabs(
                    rrb.TextLogView(origin=DECISIONS, name="Decisions"),
                    rrb.TextDocumentView(origin=SELECTION, name="Selection"),
                    rrb.TextDocumentView(origin=VERDICT, name="Verdict"),
                ),
            ),
            column_shares=[2, 2, 1],
        ),
        collapse_panels=True,
    )


def open_recording(path: Path | str, recording_id: str, *, selected_rollout: int = 0) -> rr.RecordingStream:
    """A new stream writing ``path`` (overwritten if it exists) with the default blueprint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=build_blueprint(selected_rollout))
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush everything to the file and detach the sink."""
    rec.flush()
    rec.disconnect()


def select_rollout(rec: rr.RecordingStream, i: int) -> None:
    """Point the blueprint's rollout views at rollout i."""
    rec.send_blueprint(build_blueprint(i))


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _frame_index(n: int) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(FRAME, sequence=np.arange(n))]


def _transform(T: np.ndarray) -> rr.Transform3D:
    T = np.asarray(T, dtype=np.float64)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def backproject_depth(depth: np.ndarray, camera: t.Camera, max_points: int = MAX_CLOUD_POINTS
                      ) -> tuple[np.ndarray, np.ndarray]:
    """World points of valid depth pixels (evenly subsampled to <= max_points) and their flat pixel indices."""
    h, w = depth.shape
    idx = np.flatnonzero(np.isfinite(depth) & (depth > 0))
    if idx.size > max_points:
        idx = idx[np.linspace(0, idx.size - 1, max_points).astype(np.int64)]
    v, u = np.divmod(idx, w)
    z = depth.reshape(-1)[idx].astype(np.float64)
    K = np.asarray(camera.K, dtype=np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    T = np.asarray(camera.T_world_cam, dtype=np.float64)
    return np.stack([x, y, z], 1) @ T[:3, :3].T + T[:3, 3], idx


def log_observation(rec: rr.RecordingStream, obs: t.Observation) -> None:
    """Camera pose and intrinsics, RGB (PNG), depth (metres) and the coloured point cloud, static."""
    cam = obs.camera
    rec.log(CAMERA, _transform(cam.T_world_cam), static=True)
    rec.log(CAMERA, rr.Pinhole(image_from_camera=np.asarray(cam.K), resolution=[cam.width, cam.height],
                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1), static=True)
    rec.log(CAMERA_RGB, rr.EncodedImage(contents=_png(obs.rgb), media_type="image/png"), static=True)
    rec.log(CAMERA_DEPTH, rr.DepthImage(np.asarray(obs.depth, dtype=np.float32), meter=1.0), static=True)
    pts, idx = backproject_depth(np.asarray(obs.depth), cam)
    colors = np.asarray(obs.rgb).reshape(-1, 3)[idx]
    rec.log(CLOUD, rr.Points3D(pts, colors=colors, radii=0.002), static=True)


def log_keypoints(rec: rr.RecordingStream, kps: t.Keypoints) -> None:
    """Keypoints labelled by index: in 3D (world) and 2D (on the camera image), static."""
    labels = [str(i) for i in range(kps.count)]
    class_ids = np.asarray(kps.instance_ids, dtype=np.uint16)
    rec.log(KEYPOINTS, rr.Points3D(kps.xyz, labels=labels, class_ids=class_ids, radii=0.006), static=True)
    rec.log(CAMERA_KEYPOINTS, rr.Points2D(kps.uv, labels=labels, class_ids=class_ids, radii=3.0), static=True)


def log_rollouts(rec: rr.RecordingStream, rollouts: t.RolloutSet, plaus: t.Plausibility | None = None) -> None:
    """Every rollout's frames as JPEG on the ``frame`` timeline (and s_vis when given)."""
    for r in rollouts.rollouts:
        blobs = [_jpeg(f) for f in r.frames]
        rec.send_columns(f"{rollout_path(r.index)}/frames", indexes=_frame_index(len(blobs)),
                         columns=rr.EncodedImage.columns(blob=blobs, media_type=["image/jpeg"] * len(blobs)))
    if plaus is not None:
        log_rollouts_scores(rec, plaus)


def log_rollouts_scores(rec: rr.RecordingStream, plaus: t.Plausibility) -> None:
    """s_vis of every rollout: a static scalar per rollout and a bar chart over rollouts."""
    s = np.asarray(plaus.s_vis, dtype=np.float64)
    for i, v in enumerate(s):
        rec.log(f"{rollout_path(i)}/s_vis", rr.Scalars(float(v)), static=True)
    rec.log(SCORES, rr.BarChart(s), static=True)


def log_tracks(rec: rr.RecordingStream, track2d: t.Track2D | None, track3d: t.Track3D | None) -> None:
    """Per-frame visible 2D tracks and valid lifted 3D keypoints of one rollout (either may be None)."""
    for name, tr, pts, mask in (
        ("tracks2d", track2d, None if track2d is None else track2d.uv, None if track2d is None else track2d.visible),
        ("keypoints3d", track3d, None if track3d is None else track3d.xyz, None if track3d is None else track3d.valid),
    ):
        if tr is None:
            continue
        mask = np.asarray(mask, dtype=bool)
        n_t, n_k = mask.shape
        ids = np.broadcast_to(np.arange(n_k), (n_t, n_k))[mask]
        archetype = rr.Points2D if name == "tracks2d" else rr.Points3D
        cols = archetype.columns(positions=np.asarray(pts)[mask], labels=[str(i) for i in ids],
                                 class_ids=ids.astype(np.uint16)).partition(mask.sum(1))
        rec.send_columns(f"{rollout_path(tr.rollout)}/{name}", indexes=_frame_index(n_t), columns=cols)


def log_costs(rec: rr.RecordingStream, cost: t.RolloutCost, names: Sequence[str]) -> None:
    """Each constraint's raw value (<= 0 satisfied) over the rollout's frames, plus the total as static."""
    values = np.asarray(cost.values, dtype=np.float64)
    base = f"{rollout_path(cost.rollout)}/cost"
    for c, name in enumerate(names):
        if c >= values.shape[1]:
            break
        rec.log(f"{base}/{name}", rr.SeriesLines(names=name), static=True)
        rec.send_columns(f"{base}/{name}", indexes=_frame_index(values.shape[0]),
                         columns=rr.Scalars.columns(scalars=values[:, c]))
    rec.log(f"{rollout_path(cost.rollout)}/total_cost", rr.Scalars(float(cost.total)), static=True)


def _decisions_markdown(sel: t.Selection) -> str:
    lines = [f"# Selection (eps = {sel.eps:g})", "",
             f"accepted: **{'none' if sel.accepted is None else f'rollout {sel.accepted}'}**, "
             f"fallback {sel.fallback}, diagnostics {'on' if sel.use_diagnostics else 'off'}", "",
             "| rank | rollout | s_vis | lifted | cost | status | reason |", "|---|---|---|---|---|---|---|"]
    for d in sel.decisions:
        cost = "-" if d.cost is None else f"{d.cost:.4g}"
        reason = d.reason.replace("|", "\\|")
        lines.append(f"| {d.rank} | {d.rollout} | {d.s_vis:.4g} | {'yes' if d.lifted else 'no'} | {cost} "
                     f"| {d.status} | {reason} |")
    return "\n".join(lines)


def log_selection(rec: rr.RecordingStream, selection: t.Selection) -> None:
    """The decision table (markdown), each rollout's status, and one log line per decision."""
    rec.log(SELECTION, rr.TextDocument(_decisions_markdown(selection), media_type=rr.MediaType.MARKDOWN), static=True)
    for d in selection.decisions:
        rec.log(f"{rollout_path(d.rollout)}/status", rr.TextDocument(f"{d.status}: {d.reason}"), static=True)
        level = "INFO" if d.status in ("accepted", "fallback") else ("WARN" if d.status == "rejected" else "DEBUG")
        rec.log(DECISIONS, rr.TextLog(f"rollout {d.rollout} (rank {d.rank}) {d.status}: {d.reason}",
                                      level=level, color=STATUS_COLORS.get(d.status)))


def _gripper_boxes(width: float) -> rr.Boxes3D:
    """Two fingers and a palm in the gripper frame (x closing, z approach, origin between the fingertips)."""
    hw = max(float(width), 0.01) / 2
    return rr.Boxes3D(
        centers=[[-hw - 0.004, 0, -0.02], [hw + 0.004, 0, -0.02], [0, 0, -0.044]],
        half_sizes=[[0.004, 0.008, 0.02], [0.004, 0.008, 0.02], [hw + 0.008, 0.008, 0.004]],
        colors=[(200, 200, 210)] * 3, fill_mode="solid")


def log_grasp(rec: rr.RecordingStream, grasp: t.Grasp) -> None:
    """The grasp pose, a gripper drawn in it, the approach arrow and the contacts (gripper frame), static."""
    T = np.asarray(grasp.T_world_grasp, dtype=np.float64)
    rec.log(GRASP, _transform(T), static=True)
    rec.log(GRASP, rr.TransformAxes3D(0.05), static=True)
    rec.log(f"{GRASP}/gripper", _gripper_boxes(grasp.width), static=True)
    rec.log(f"{GRASP}/approach", rr.Arrows3D(origins=[[0, 0, -0.12]], vectors=[[0, 0, 0.07]],
                                             colors=[(255, 200, 0)]), static=True)
    contacts = (np.asarray(grasp.contacts, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]  # world -> gripper
    rec.log(f"{GRASP}/contacts", rr.Points3D(contacts, radii=0.004, colors=[(255, 0, 255)],
                                             labels=[f"q={grasp.quality:.2f}", ""]), static=True)


def log_trajectory(rec: rr.RecordingStream, name: str, traj: t.Trajectory) -> None:
    """The path as a line strip (static) and the gripper pose per frame under ``{name}/ee``."""
    Ts = np.asarray(traj.T_world_ee, dtype=np.float64)
    base = f"{TRAJECTORY}/{name}"
    color = (60, 140, 255) if name == "xi0" else (255, 120, 30)
    rec.log(base, rr.LineStrips3D([Ts[:, :3, 3]], colors=[color], radii=0.002, labels=[traj.source]), static=True)
    rec.send_columns(f"{base}/ee", indexes=_frame_index(len(Ts)),
                     columns=rr.Transform3D.columns(translation=Ts[:, :3, 3], mat3x3=Ts[:, :3, :3]))
    rec.log(f"{base}/ee", rr.TransformAxes3D(0.03), static=True)
    rec.log(f"{base}/ee/gripper", _gripper_boxes(0.04), static=True)


def log_opt_trace(rec: rr.RecordingStream, trace: t.OptTrace) -> None:
    """Objective, fidelity and per-constraint cost per iterate on ``iteration``; each iterate's path."""
    n = len(trace.objective)
    idx = [rr.TimeColumn(ITERATION, sequence=np.arange(n))]
    rec.send_columns(f"{OPTIMIZER}/objective", indexes=idx,
                     columns=rr.Scalars.columns(scalars=np.asarray(trace.objective, dtype=np.float64)))
    rec.send_columns(f"{OPTIMIZER}/fidelity", indexes=idx,
                     columns=rr.Scalars.columns(scalars=np.asarray(trace.fidelity, dtype=np.float64)))
    costs = np.asarray(trace.constraint_costs, dtype=np.float64)
    for c, name in enumerate(trace.constraint_names):
        rec.send_columns(f"{OPTIMIZER}/cost/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=costs[:, c]))
    paths = np.asarray(trace.iterates, dtype=np.float64)[:, :, :3]
    rec.send_columns(TRAJECTORY_ITERATE, indexes=idx,
                     columns=rr.LineStrips3D.columns(strips=list(paths)).partition(np.ones(n, dtype=np.int64)))
    rec.log(f"{OPTIMIZER}/summary", rr.TextDocument(
        f"{'converged' if trace.success else 'did not converge'}: {trace.message}; nit {trace.nit}, "
        f"nfev {trace.nfev}, {trace.duration_s:.3f} s"), static=True)


def log_verdict(rec: rr.RecordingStream, verdict: t.Verdict) -> None:
    """The trial outcome with its source and measured numbers."""
    word = verdict_word(verdict)
    rows = "\n".join(f"| {k} | {v} |" for k, v in verdict.details.items() if k != "preflight")
    checks = "\n".join(f"- {'ok' if c['ok'] else 'FAIL'} {c['name']}: {c['detail']}"
                       for c in verdict.details.get("preflight", []))
    text = (f"# {word} ({verdict.source})\n\n{verdict.reason}\n\n"
            f"| measure | value |\n|---|---|\n{rows}" + (f"\n\n## Pre-flight\n\n{checks}" if checks else ""))
    rec.log(VERDICT, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    good = word in ("SUCCESS", "PLAN OK")
    rec.log(DECISIONS, rr.TextLog(f"verdict ({verdict.source}): {word.lower()} - {verdict.reason}",
                                  level="INFO" if good else ("WARN" if word == "NOT JUDGED" else "ERROR")))
