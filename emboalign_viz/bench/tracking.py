"""`bench tracking`: the tracker and the lifting measured against the embedded world's truth.

Each trial runs the pipeline's own stages (a `Trial` with `lift_all=True`, up to selection), then
compares, per rollout, the tracker's 2D tracks and the completed lifted 3D tracks with the world's
true keypoint tracks (`pipeline.sim._truth.keypoint_tracks`, evaluation-only data: only the
benchmarks read it). A keypoint counts at frame t when the world's truth says it is visible there,
not the tracker's flag: its object is visible (a keypoint on place-securely's painted mark, not an
object, lies on the static table), its true projection is in the image and in front of
the camera, and nothing nearer covers its pixel (its true camera depth is at most the rendered depth
there plus `VISIBILITY_TOLERANCE_M`). Figures are pooled per task and rollout label.
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from emboalign_viz.bench.tasks import seeds_text
from emboalign_viz.bench.trials import trial_config
from pipeline.core.config import TASKS
from pipeline.constraints import spatial_cost
from pipeline.core.types import Camera, DepthFit, Track3D
from pipeline.depth.lifting import project
from pipeline.graph import Trial
from pipeline.selection import rollout_costs
from pipeline.sim import rendered_depth
from pipeline.sim._truth import keypoint_tracks

VISIBILITY_TOLERANCE_M = 0.01  # a keypoint up to 1 cm behind the rendered surface at its pixel is on it
MOVING_PX = 2.0  # keypoints whose true image position moves more than this are also reported on their own
TARGETS = {"err2d_median_px": 2.0, "err2d_p95_px": 6.0, "err3d_median_mm": 5.0, "err3d_p95_mm": 15.0,
           "clean_rejected_fraction": 0.05}  # issue 10's targets on clean rollouts (reported, not asserted)
_FIGURE = {"clean_rejected_fraction": "rejected_fraction"}  # target name -> figure name where they differ


@dataclass(frozen=True)
class RolloutErrors:
    """One rollout's tracking and lifting errors over the frames where its keypoints truly show."""

    task: str
    seed: int
    rollout: int
    label: str
    err2d_px: np.ndarray  # (n,) 2D error of the tracker at each truth-visible (frame, keypoint)
    err3d_m: np.ndarray  # (n,) 3D error of the completed lifted track at the same (frame, keypoint); nan: not finite
    moving: np.ndarray  # (n,) bool: the keypoint's true image position moves more than MOVING_PX in the rollout
    visible_fraction: float  # truth-visible (frame, keypoint) pairs over all of them
    cost: float | None  # the spatial cost of Eq. 4 (None: not lifted)
    rejected: bool  # cost > eps: a constraint rejects this rollout
    truth_cost: float | None = None  # the same program's cost on the world's true 3D keypoint tracks
    truth_rejected: bool = False  # truth_cost > eps: the program itself rejects the rollout, whatever the tracking


def project_tracks(camera: Camera, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (..., 3) to pixels (..., 2) and their camera z-depth (...) (`lifting.project`, any shape)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    uv, z = project(xyz.reshape(-1, 3), camera)
    return uv.reshape(xyz.shape[:-1] + (2,)), z.reshape(xyz.shape[:-1])


def truth_visible(uv: np.ndarray, z: np.ndarray, object_visible: np.ndarray, depth: np.ndarray,
                  tol: float = VISIBILITY_TOLERANCE_M) -> np.ndarray:
    """(T, K) bool: the keypoint is seen at t (object visible, in the image, not covered by a nearer surface).

    `uv` (T, K, 2) and `z` (T, K) are the true projections, `object_visible` (T, K) the truth's
    per-object flag, `depth` (T, H, W) the rendered z-depth (0 = nothing rendered there).
    """
    T, H, W = depth.shape
    ui = np.rint(np.nan_to_num(uv[..., 0], nan=-1.0)).astype(np.int64)
    vi = np.rint(np.nan_to_num(uv[..., 1], nan=-1.0)).astype(np.int64)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H) & (z > 0)
    t_idx = np.broadcast_to(np.arange(T)[:, None], ui.shape)
    d = depth[t_idx, np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)]
    uncovered = (d <= 0) | (z <= d + tol)
    return object_visible & inside & uncovered


def rollout_errors(trial: Trial, i: int, task: str, seed: int) -> RolloutErrors:
    """Errors of rollout i of a trial run with `lift_all` (its tracks, lifting and cost) against the truth."""
    world, private = trial.world, trial.sim_private
    kp = trial.outputs["keypoints"]
    depth = rendered_depth(world, private, i)
    true_xyz = keypoint_tracks(world, private, i, kp, depth)  # (T, K, 3)
    cam = world.camera
    true_uv, z = project_tracks(cam, true_xyz)
    truth = private.rollouts[i]
    # A keypoint on something that is not an object (place-securely's painted mark) is on the static
    # table: only what covers it hides it.
    shown = np.ones((truth.visible.shape[1], kp.count), bool)
    for k, name in enumerate(kp.object_names):
        if name in world.object_names:
            shown[:, k] = truth.visible[world.index(name)]
    vis = truth_visible(true_uv, z, shown, depth)
    t2 = trial.outputs["tracking"].get(i)
    t3 = trial.outputs["depth"].get(i)
    err2d = np.linalg.norm(t2.uv - true_uv, axis=-1)[vis]
    e3 = np.linalg.norm(t3.xyz - true_xyz, axis=-1)[vis]
    travel = np.nanmax(np.linalg.norm(true_uv - true_uv[:1], axis=-1), axis=0)  # (K,) px
    moving = np.broadcast_to(travel > MOVING_PX, vis.shape)[vis]
    cost = trial.outputs["selection"].cost(i)
    total = None if cost is None else float(cost.total)
    truth_total = truth_cost(trial, i, true_xyz)
    eps = trial.config.eps
    return RolloutErrors(task=task, seed=seed, rollout=i, label=truth.label, err2d_px=err2d,
                         err3d_m=e3, moving=moving, visible_fraction=float(vis.mean()) if vis.size else 0.0,
                         cost=total, rejected=total is not None and total > eps,
                         truth_cost=truth_total, truth_rejected=truth_total > eps)


def truth_cost(trial: Trial, i: int, true_xyz: np.ndarray) -> float:
    """Eq. 4 of the trial's program on rollout i's TRUE keypoint tracks (T, K, 3): what selection would
    say with perfect tracking and lifting. A clean rollout rejected here is the program's fault, a
    defect accepted here is one the program cannot see."""
    # The cost reads only the keypoints; the depth fit is a placeholder (the truth needs none).
    fit = DepthFit(1.0, 0.0, 0.0, 1.0, np.zeros((1, 1), np.float32), "depth")
    oracle = Track3D(rollout=i, xyz=true_xyz, valid=np.ones(true_xyz.shape[:2], bool), depth_fit=fit, backend="truth")
    cost = rollout_costs(trial.sandbox, trial.program, [oracle], trial.outputs["keypoints"].instance_ids,
                         trial.scope_mask(), spatial_cost)[0]
    return float(cost.total)


def _stats(values: np.ndarray, scale: float) -> tuple[float | None, float | None]:
    if values.size == 0:
        return None, None
    return round(float(np.median(values)) * scale, 3), round(float(np.percentile(values, 95)) * scale, 3)


def _errors(e2: np.ndarray, e3: np.ndarray) -> dict[str, Any]:
    m2, p2 = _stats(e2, 1.0)
    finite = np.isfinite(e3)
    m3, p3 = _stats(e3[finite], 1000.0)
    return {"points": int(e2.size), "err2d_median_px": m2, "err2d_p95_px": p2, "err3d_median_mm": m3,
            "err3d_p95_mm": p3, "nonfinite_3d": int((~finite).sum())}


def summarize(rows: list[RolloutErrors]) -> dict[str, Any]:
    """Pooled figures of some rollouts: 2D px and 3D mm median / p95, and how many a constraint rejects.

    The same errors over the moving keypoints only are under "moving" (static keypoints, tracked
    almost exactly, dominate the pooled median).
    """
    e2 = np.concatenate([r.err2d_px for r in rows]) if rows else np.zeros(0)
    e3 = np.concatenate([r.err3d_m for r in rows]) if rows else np.zeros(0)
    mv = np.concatenate([r.moving for r in rows]) if rows else np.zeros(0, bool)
    rejected = sum(r.rejected for r in rows)
    truth_rejected = sum(r.truth_rejected for r in rows)
    return {"rollouts": len(rows), **_errors(e2, e3), "moving": _errors(e2[mv], e3[mv]),
            "visible_fraction": None if not rows else round(float(np.mean([r.visible_fraction for r in rows])), 4),
            "rejected_by_constraint": rejected,
            "rejected_fraction": None if not rows else round(rejected / len(rows), 4),
            "rejected_on_true_tracks": truth_rejected}


def bench_tracking(tasks: tuple[str, ...] = TASKS, seeds: tuple[int, ...] = (100,),
                   progress: Callable[[str], None] | None = None, n_rollouts: int | None = None,
                   n_frames: int | None = None) -> dict[str, Any]:
    """Tracking, lifting and clean-rollout rejection against the world's truth, per task and label.

    Each (task, seed) runs a `Trial` with every rollout tracked and lifted, up to selection, with
    the pipeline's default backends and eps. Returns every figure: `per_task[task][label]`,
    `per_label[label]` pooled over the tasks, and `clean` (the issue's targets against them).
    """
    progress = progress or (lambda text: sys.stderr.write(text + "\n"))
    rows: list[RolloutErrors] = []
    t0 = time.perf_counter()
    for task in tasks:
        for seed in seeds:
            cfg = trial_config(task, seed, n_rollouts, n_frames)
            t1 = time.perf_counter()
            with Trial(cfg) as trial:
                recs = trial.run_all(until="selection")
                if recs[-1].stage != "selection" or recs[-1].state in ("failed", "cancelled"):
                    raise ValueError(f"bench tracking: {task} seed {seed}: stage {recs[-1].stage} "
                                     f"{recs[-1].state}: {recs[-1].error or recs[-1].note}")
                trial_rows = [rollout_errors(trial, i, task, seed) for i in range(trial.outputs["rollouts"].count)]
            rows += trial_rows
            clean = summarize([r for r in trial_rows if r.label == "clean"])
            progress(f"bench tracking: {task} seed {seed}: {len(trial_rows)} rollouts in "
                     f"{time.perf_counter() - t1:.0f} s; clean 2D median {clean['err2d_median_px']} px, "
                     f"3D median {clean['err3d_median_mm']} mm, rejected {clean['rejected_by_constraint']}"
                     f"/{clean['rollouts']}")
    by: dict[str, dict[str, list[RolloutErrors]]] = defaultdict(lambda: defaultdict(list))
    by_label: dict[str, list[RolloutErrors]] = defaultdict(list)
    for r in rows:
        by[r.task][r.label].append(r)
        by_label[r.label].append(r)
    clean = summarize(by_label.get("clean", []))
    got = {k: clean[_FIGURE.get(k, k)] for k in TARGETS}
    meets = {k: None if got[k] is None else got[k] <= v for k, v in TARGETS.items()}
    return {
        "tasks": list(tasks),
        "seeds": list(seeds),
        "visibility_tolerance_m": VISIBILITY_TOLERANCE_M,
        "per_task": {t: {lab: summarize(rs) for lab, rs in sorted(by[t].items())} for t in tasks},
        "per_label": {lab: summarize(rs) for lab, rs in sorted(by_label.items())},
        "clean": {**clean, "targets": TARGETS, "meets_target": meets},
        "per_rollout": [{"task": r.task, "seed": r.seed, "rollout": r.rollout, "label": r.label, "cost": r.cost,
                         "rejected": r.rejected, "truth_cost": r.truth_cost, **summarize([r])} for r in rows],
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def _cell(x: float | None, fmt: str = ".2f") -> str:
    return "-" if x is None else format(x, fmt)


def format_bench_tracking(result: dict[str, Any]) -> str:
    """The per task x label table of `bench_tracking`, then the clean totals against the targets."""
    head = (f"{'task':<16}{'label':<18}{'n':>4}{'2D med':>8}{'2D p95':>8}{'3D med':>8}{'3D p95':>8}"
            f"{'| mv 2D':>9}{'mv p95':>8}{'mv 3D':>8}{'mv p95':>8}{'vis':>6}{'rej.':>7}{'truth':>7}")
    title = (f"Tracking against the world's truth (seeds {seeds_text(result['seeds'])}; 2D px, 3D mm, over "
             f"truth-visible frames; mv: moving keypoints only; rej.: rejected by a constraint; truth: rejected by the same "
             f"program on the true 3D tracks)")
    lines = [title, head, "-" * len(head)]

    def row(task: str, label: str, d: dict[str, Any]) -> str:
        m = d["moving"]
        return (f"{task:<16}{label:<18}{d['rollouts']:>4}{_cell(d['err2d_median_px']):>8}"
                f"{_cell(d['err2d_p95_px']):>8}{_cell(d['err3d_median_mm'], '.1f'):>8}"
                f"{_cell(d['err3d_p95_mm'], '.1f'):>8}{'| ':>3}{_cell(m['err2d_median_px']):>6}"
                f"{_cell(m['err2d_p95_px']):>8}{_cell(m['err3d_median_mm'], '.1f'):>8}"
                f"{_cell(m['err3d_p95_mm'], '.1f'):>8}{_cell(d['visible_fraction']):>6}"
                f"{d['rejected_by_constraint']:>4}/{d['rollouts']:<2}"
                f"{d['rejected_on_true_tracks']:>4}/{d['rollouts']:<2}")

    for task, labels in result["per_task"].items():
        for label, d in labels.items():
            lines.append(row(task, label, d))
    lines.append("-" * len(head))
    for label, d in result["per_label"].items():
        lines.append(row("all", label, d))
    c = result["clean"]
    lines.append("")
    lines.append("clean rollouts against the targets: "
                 + ", ".join(f"{k} {c[_FIGURE.get(k, k)]} "
                             f"(<= {v}: {'yes' if c['meets_target'][k] else 'no'})"
                             for k, v in c["targets"].items()))
    lines.append(f"wall {result['wall_s']:.0f} s")
    return "\n".join(lines)
