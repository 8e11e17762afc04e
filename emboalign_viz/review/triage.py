"""Failure triage: a suggested failure mode, with its evidence and a confidence, for a trial that failed
or accepted nothing.

The modes are the paper's five (`FAILURE_MODES`). Each rule below reads stored stage outputs only
(`StoredTrial`) and scores one mode in [0, 1] with the evidence that made it; the suggestion is the
mode with the highest score. The rules, in the order a failure propagates:

- depth estimation: the calibrated depth disagrees with the observation where the affine fit was made,
  or objects that stay still in the image move in the lifted depth; when it does, the lifted keypoints
  are unreliable, so the video rules below are discounted by it;
- VLM keypoint referring: a constraint reads a keypoint on an object its own docstring does not name
  (or on the background); the program grasps an object that no rollout moves; or a constraint that
  reads only objects no rollout moves is violated by the same amount in every rollout;
- video generation quality: the rollout that was followed (or, with nothing accepted, the lifted ones)
  jumps, deforms or loses the moving object, or does not do the task in its own keypoints;
- retargeting failure: neither grasp contact touches the object's observed surface, the grasp centre is
  not where its contacts are, the executed gripper closed on nothing (by the executor's own checks), or
  the gripper itself hit the scene;
- when every stage says the plan satisfies the constraints, the grasp held and the task still failed,
  the constraints do not say what the task needs: keypoint referring (with retargeting second);
- other: what is left.

Thresholds are physical sizes (metres) stated beside each rule, not fitted to any seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from emboalign_viz.review.signals import (
    contact_distance,
    grasp_hold,
    grasped_surface,
    image_still_depth_moving,
    moving_object,
    object_motion,
    program_refs,
)
from emboalign_viz.review.stored import StoredTrial, verdict_of
from emboalign_viz.store.annotations import FAILURE_MODES
from pipeline.core.config import PipelineConfig
from pipeline.selection.eq5 import format_runs

MODES = FAILURE_MODES  # the paper's five, as the annotation store names them

DEPTH_RMSE_OK = 0.005  # m: the affine fit's residual on frame 0 up to which depth is trusted
DEPTH_RMSE_BAD = 0.012  # m: ... and from which it is certainly wrong
JUMP_MIN = 0.04  # m: a one-frame centroid step this large (and JUMP_RATIO x the typical step) is a jump
JUMP_RATIO = 4.0
DRIFT_BAD = 0.012  # m: RMS change of an object's pairwise keypoint distances: it deformed
VANISHED_FRAMES = 3  # frames with half an object's keypoints vanished
GRASP_CONTACT_OFF = 0.01  # m: the nearer grasp contact this far from the object's observed surface
GRASP_TCP_OFF = 0.01  # m: the grasp centre this far from the middle of its own contacts
GRASP_OUTSIDE = 0.003  # m: the grasp centre this far outside what the fingers close on (along the closing axis) ...
GRASP_OFF_CENTRE = 0.02  # m: ... and this far from its middle: weak (one view sees one side of an object)
STILL_DEPTH_MOVES = 0.01  # m: an object still in the image (1.5 px) whose lifted position moves this much
FIT_RESIDUAL_BAD = 0.02  # m: the retarget's per-frame rigid-fit residual
PENETRATION_BAD = 0.005  # m: the executor's own rule for a body entering another
STATIC_TRAVEL = 0.01  # m: an object whose centroid travels less is static in that rollout
OTHER_SCORE = 0.3
DEFAULT_EPS = PipelineConfig().eps  # "does the task": the pipeline's own default eps, whatever eps a run used
# The stage outputs the rules read (what a stored session needs to load for its triage).
TRIAGE_STAGES = ("observation", "keypoints", "constraints", "plausibility", "tracking", "depth", "selection",
                 "grasp", "retarget", "optimize", "execute")
# A jump, a deformation or a vanishing in the lifted tracks is supporting evidence only: the embedded
# tracker loses a carried object under the gripper on clean rollouts too (7-15 cm jumps measured).
TRACK_SHAPE_MAX = 0.5


@dataclass(frozen=True)
class Evidence:
    """One finding: the stage it comes from, in words and numbers, and what it concerns."""

    mode: str
    stage: str
    text: str
    score: float
    rollout: int | None = None
    timesteps: tuple[int, ...] = ()
    keypoints: tuple[int, ...] = ()


@dataclass(frozen=True)
class Triage:
    """The suggestion for one trial (mode None: it succeeded, or it has not got far enough to judge)."""

    session: str
    outcome: str  # "success" | "failure" | "nothing-accepted" | "not-run"
    mode: str | None
    confidence: float
    evidence: tuple[Evidence, ...]  # of the suggested mode first, strongest first
    scores: dict[str, float] = field(default_factory=dict)
    summary: str = ""


def _outcome(stored: StoredTrial) -> str:
    verdict = verdict_of(stored)
    if verdict is not None:
        return "success" if verdict.success else "failure"
    sel = stored.get("selection")
    if sel is not None and sel.selection.accepted is None:
        return "nothing-accepted"
    return "not-run"


def _depth_rules(stored: StoredTrial) -> list[Evidence]:
    lifted, tracks2d, kp = stored.get("depth"), stored.get("tracking"), stored.get("keypoints")
    if lifted is None or not lifted.tracks:
        return []
    out = []
    fits = [(tr.rollout, tr.depth_fit) for tr in lifted.tracks]
    r, fit = max(fits, key=lambda x: x[1].residual_rmse)
    med = float(np.median([f.residual_rmse for _, f in fits]))
    score = float(np.clip((med - DEPTH_RMSE_OK) / (DEPTH_RMSE_BAD - DEPTH_RMSE_OK), 0.0, 1.0))
    if score > 0:
        out.append(Evidence("depth-estimation", "depth",
                            f"calibrated depth disagrees with the observation by {med * 100:.1f} cm RMS on frame 0 "
                            f"(median of {len(fits)} lifted rollout(s); rollout {r}: {fit.residual_rmse * 100:.1f} cm, "
                            f"alpha {fit.alpha:.3g}, beta {fit.beta:.3g}, {fit.inlier_fraction:.0%} inliers): more "
                            f"than an affine scale and shift can explain", score, rollout=r))
    if tracks2d is None or kp is None:
        return out
    found = []
    for tr in lifted.tracks:
        t2 = tracks2d.get(tr.rollout)
        if t2 is None:
            continue
        for name, px, travel, ts in image_still_depth_moving(t2, tr, kp):
            found.append((travel, tr.rollout, name, px, ts))
    moving = [f for f in found if f[0] > STILL_DEPTH_MOVES]
    n_roll = len({f[1] for f in moving})
    if moving and n_roll * 2 >= len(lifted.tracks):
        travel, r, name, px, ts = max(moving)
        score = float(np.clip(0.5 + 0.4 * (travel - STILL_DEPTH_MOVES) / STILL_DEPTH_MOVES, 0.5, 0.95))
        out.append(Evidence("depth-estimation", "depth",
                            f"{name} stays within {px:.1f} px in rollout {r}'s image, yet its lifted position moves "
                            f"{travel * 100:.1f} cm at t={format_runs(ts)} ({n_roll} of {len(lifted.tracks)} lifted "
                            f"rollouts show a still object moving in depth): the calibrated depth is not consistent "
                            f"over time", score, rollout=r, timesteps=ts))
    return out


def _violated(stored: StoredTrial, name: str) -> tuple[int, int, list[float]]:
    """(lifted rollouts violating `name`, lifted rollouts, each one's largest value)."""
    sel = stored.get("selection")
    if sel is None:
        return 0, 0, []
    n_v, vals = 0, []
    for c in sel.costs:
        if name in c.per_constraint and math.isfinite(c.per_constraint[name]):
            v = next((x.max_value for x in c.violations if x.constraint == name), None)
            vals.append(0.0 if v is None else float(v))
            n_v += v is not None
    return n_v, len(sel.costs), vals


def _referring_rules(stored: StoredTrial, all_motions: dict[int, list]) -> list[Evidence]:
    prog, kp, obs = stored.get("constraints"), stored.get("keypoints"), stored.get("observation")
    if prog is None or kp is None or obs is None:
        return []
    out = []
    refs = program_refs(prog, kp, obs.instance_names)
    violated = {ref.constraint: _violated(stored, ref.constraint) for ref in refs}
    for ref in refs:
        n_v, n, vals = violated[ref.constraint]
        hurts = n > 0 and n_v >= max(1, (n + 1) // 2)
        for ks, what in ((ref.unnamed_reads, f"on {', '.join(sorted({kp.object_names[k] for k in ref.unnamed_reads}))}, "
                                              f"which its docstring does not name (it names "
                                              f"{', '.join(ref.named_objects) or 'no object'})"),
                         (ref.background_reads, "on the table / background, not on an object")):
            if not ks:
                continue
            label = ", ".join(map(str, ks))
            out.append(Evidence("vlm-keypoint-referring", "constraints",
                                f"keypoint{'s' if len(ks) > 1 else ''} {label}, read by {ref.constraint}, "
                                f"{'sit' if len(ks) > 1 else 'sits'} {what}; it is violated in {n_v} of {n} lifted "
                                f"rollouts", 0.9 if hurts else 0.45, keypoints=tuple(ks)))
        for k, group in ref.odd_in_group:
            others = [j for j in group if j != k]
            out.append(Evidence("vlm-keypoint-referring", "constraints",
                                f"keypoint {k} ({kp.object_names[k]}) is combined in {ref.constraint} with keypoints "
                                f"{', '.join(map(str, others))} of {kp.object_names[others[0]]}: the only one of its "
                                f"object in that group", 0.7, keypoints=(k,)))
    # the program grasps an object that the rollouts do not move
    g = prog.grasp_keypoint
    if g is not None and 0 <= g < kp.count and len(all_motions) >= 2:
        gname = kp.object_names[g]
        movers = [moving_object(m) for m in all_motions.values()]
        other = [m.name for m in movers if m is not None and m.name != gname and m.travel > STATIC_TRAVEL]
        if len(other) * 3 >= 2 * len(movers):
            top = max(set(other), key=other.count)
            out.append(Evidence("vlm-keypoint-referring", "constraints",
                                f"the grasp keypoint {g} is on {gname}, but {len(other)} of {len(movers)} lifted "
                                f"rollouts move {top}", 0.8, keypoints=(g,)))
    # a constraint over static objects that (nearly) every rollout violates alike: no video can satisfy it
    if len(all_motions) >= 3:
        names = {m.name for ms in all_motions.values() for m in ms}
        static = {n for n in names if 3 * sum(m.travel <= STATIC_TRAVEL for ms in all_motions.values() for m in ms
                                               if m.name == n) >= 2 * len(all_motions)}
        for ref in refs:
            n_v, n, vals = violated[ref.constraint]
            if n < 3 or 3 * n_v < 2 * n or not ref.read_objects or not set(ref.read_objects) <= static:
                continue
            med = float(np.median(vals))
            spread = float(np.median(np.abs(np.asarray(vals) - med)))
            if med > 0 and spread <= 0.1 * med:
                out.append(Evidence("vlm-keypoint-referring", "constraints",
                                    f"{ref.constraint} reads only keypoints of {', '.join(ref.read_objects)}, which "
                                    f"the rollouts leave where it is, and {n_v} of {n} lifted rollouts violate it by "
                                    f"{med * 100:.1f} cm alike (median deviation {spread * 100:.2f} cm): no video can "
                                    f"satisfy it; check the keypoints it references ({', '.join(map(str, ref.reads))})",
                                    0.85, keypoints=ref.reads))
    # the docstring names keypoints by number, and the code reads another
    for ref in refs:
        extra = [k for k in ref.reads if ref.named_keypoints and k not in ref.named_keypoints]
        missing = [k for k in ref.named_keypoints if k not in ref.reads]
        if extra and missing:
            n_v, n, _ = violated[ref.constraint]
            out.append(Evidence("vlm-keypoint-referring", "constraints",
                                f"{ref.constraint}'s docstring names keypoint{'s' if len(ref.named_keypoints) > 1 else ''} "
                                f"{', '.join(map(str, ref.named_keypoints))}, but its code reads "
                                f"{', '.join(map(str, extra))} ({', '.join(sorted({kp.object_names[k] for k in extra}))}) "
                                f"and not {', '.join(map(str, missing))}; it is violated in {n_v} of {n} lifted rollouts",
                                0.75, keypoints=tuple(extra)))
    return out


def _video_rules(stored: StoredTrial, motions: dict[int, list], depth_score: float) -> list[Evidence]:
    """The followed rollout's own motion, or, with nothing accepted, what every lifted rollout failed on."""
    out = []
    scores = stored.get("plausibility")
    s_vis = scores.plausibility.s_vis if scores is not None else None
    prog, kp, sel = stored.get("constraints"), stored.get("keypoints"), stored.get("selection")
    g = prog.grasp_keypoint if prog is not None else None
    gname = kp.object_names[g] if (kp is not None and g is not None and 0 <= g < kp.count) else None
    keep = 1.0 - depth_score  # a depth error deforms and moves lifted keypoints too
    track, r = stored.accepted_track()
    if track is not None:
        rank = next((d.rank for d in sel.selection.decisions if d.rollout == r), None)
        vis = f" while s_vis stays low ({s_vis[r]:.4g}, rank {rank})" if s_vis is not None else ""
        for m in motions.get(r, []):
            if m.jump > max(JUMP_MIN, JUMP_RATIO * m.typical_step):
                out.append(Evidence("video-generation-quality", "tracking",
                                    f"the accepted rollout {r}'s {m.name} keypoints jump {m.jump * 100:.1f} cm between "
                                    f"t={m.jump_t - 1} and t={m.jump_t} (typical step {m.typical_step * 100:.1f} cm){vis}",
                                    keep * min(TRACK_SHAPE_MAX, 0.3 + 0.1 * m.jump / JUMP_MIN), rollout=r,
                                    timesteps=(m.jump_t - 1, m.jump_t), keypoints=m.keypoints))
            if m.drift > DRIFT_BAD:
                out.append(Evidence("video-generation-quality", "depth",
                                    f"the accepted rollout {r}'s {m.name} does not stay rigid: its keypoints' distances "
                                    f"change by {m.drift * 1000:.0f} mm RMS at t={format_runs(m.drift_ts)}",
                                    keep * min(TRACK_SHAPE_MAX, 0.3 + 0.1 * m.drift / DRIFT_BAD), rollout=r,
                                    timesteps=m.drift_ts, keypoints=m.keypoints))
            if m.vanished >= VANISHED_FRAMES and (m.name == gname or m.travel > STATIC_TRAVEL):
                out.append(Evidence("video-generation-quality", "depth",
                                    f"the accepted rollout {r}'s {m.name} vanishes: half its keypoints are lost in "
                                    f"{m.vanished} frames", keep * TRACK_SHAPE_MAX, rollout=r, keypoints=m.keypoints))
        mover = moving_object(motions.get(r, []))
        if gname is not None and mover is not None and mover.name != gname and mover.travel > STATIC_TRAVEL:
            out.append(Evidence("video-generation-quality", "tracking",
                                f"the accepted rollout {r} moves {mover.name} ({mover.travel * 100:.1f} cm), not "
                                f"{gname}, the object the program grasps", keep * 0.8, rollout=r,
                                keypoints=mover.keypoints))
        cost = sel.cost(r) if sel is not None else None
        default_eps = DEFAULT_EPS
        if cost is not None and math.isfinite(cost.total) and cost.total > default_eps:
            worst = max(cost.violations, key=lambda v: v.cost, default=None)
            what = "" if worst is None else (f": {worst.constraint} violated by up to {worst.max_value * 100:.1f} cm at "
                                             f"t={format_runs(worst.timesteps)}")
            out.append(Evidence("video-generation-quality", "selection",
                                f"the accepted rollout {r} does not do the task in its own keypoints: cost "
                                f"{cost.total:.3g} > the default eps {default_eps:g} (eps was {sel.selection.eps:.3g})"
                                f"{what}", keep * 0.75, rollout=r, timesteps=() if worst is None else worst.timesteps))
    elif sel is not None and sel.selection.accepted is None and sel.costs:
        out.append(Evidence("video-generation-quality", "selection",
                            f"none of the {len(sel.costs)} lifted rollouts meets eps {sel.selection.eps:.3g} "
                            f"(cheapest {min(c.total for c in sel.costs):.3g}): the video model did not propose a "
                            f"rollout that does the task", keep * 0.5))
    return out


def _retarget_rules(stored: StoredTrial, outcome: str, depth_score: float) -> list[Evidence]:
    out = []
    grasp, obs = stored.get("grasp"), stored.get("observation")
    if grasp is not None and obs is not None:
        pts = grasped_surface(grasp, obs)
        off, lo, hi, n = grasp_hold(grasp, pts)
        touch = contact_distance(grasp, pts)
        mid = np.asarray(grasp.contacts, dtype=np.float64).reshape(-1, 3).mean(axis=0)
        tcp_off = float(np.linalg.norm(np.asarray(grasp.T_world_grasp)[:3, 3] - mid))
        if not math.isfinite(off):
            out.append(Evidence("retargeting-failure", "grasp",
                                f"no observed point of {grasp.object_name} lies between the fingers: T_grasp holds "
                                f"nothing", 0.9))
        elif touch > GRASP_CONTACT_OFF:
            out.append(Evidence("retargeting-failure", "grasp",
                                f"neither grasp contact touches {grasp.object_name}: the nearer one is {touch * 100:.1f} "
                                f"cm from its observed surface (the fingers close on {lo * 100:.1f} to {hi * 100:.1f} "
                                f"cm of it along the closing axis): T_grasp does not hold the object where the plan "
                                f"assumes", 0.9))
        elif tcp_off > GRASP_TCP_OFF:
            out.append(Evidence("retargeting-failure", "grasp",
                                f"the grasp centre is {tcp_off * 100:.1f} cm from the middle of its own contacts: "
                                f"T_grasp is not where the grasp was found", 0.85))
        elif off > GRASP_OFF_CENTRE and (lo > GRASP_OUTSIDE or hi < -GRASP_OUTSIDE):
            out.append(Evidence("retargeting-failure", "grasp",
                                f"the grasp centre is {off * 100:.1f} cm off the middle of what its fingers close on "
                                f"({grasp.object_name} spans {lo * 100:.1f} to {hi * 100:.1f} cm along the closing "
                                f"axis, {n} observed points; one view sees one side, so this is weak)", 0.5))
    ex = stored.get("execute")
    record = ex.record if ex is not None and isinstance(ex.record, dict) else {}
    held = record.get("grasp", {}).get("attached") if isinstance(record.get("grasp"), dict) else None
    verdict = verdict_of(stored)
    failed_checks = [c.get("text", "") for c in (verdict.details.get("checks", []) if verdict is not None else [])
                     if isinstance(c, dict) and not c.get("passed", True)]
    # the executor's own judgement: a task that pushes without holding records "not attached" and passes
    if outcome == "failure" and held is False and any("grasp" in c for c in failed_checks):
        why = record["grasp"].get("why", "")
        out.append(Evidence("retargeting-failure", "execute",
                            f"the executed gripper closed on nothing{': ' + why if why else ''}", 0.85))
    gripper_hits = [c for c in record.get("contacts", []) if isinstance(c, dict) and c.get("kind") == "penetration"
                    and c.get("a") == "gripper" and float(c.get("max_depth", 0.0)) > PENETRATION_BAD]
    if outcome == "failure" and gripper_hits:
        c = max(gripper_hits, key=lambda c: c["max_depth"])
        out.append(Evidence("retargeting-failure", "execute",
                            f"the gripper itself enters {c.get('b')} by {c['max_depth'] * 1000:.0f} mm at "
                            f"t={c.get('t_s', 0.0):.2f} s: the robot's own motion, not the object's, hit the scene",
                            0.5))
    sel, opt = stored.get("selection"), stored.get("optimize")
    if outcome == "failure" and sel is not None and opt is not None and sel.selection.accepted is not None:
        cost = sel.cost(sel.selection.accepted)
        end = float(np.sum(opt.trace.constraint_costs[-1]))
        eps = DEFAULT_EPS
        if cost is not None and cost.total <= eps and end <= eps and held is not False and not gripper_hits:
            out.append(Evidence("vlm-keypoint-referring", "execute",
                                f"the accepted rollout meets eps ({cost.total:.3g}), the optimized trajectory keeps "
                                f"every constraint ({end:.3g}) and the grasp held, yet the task failed "
                                f"({ex.verdict.reason[:160] if ex is not None else 'verdict'}): the constraints do "
                                f"not say what the task needs; check the keypoints they reference",
                                0.5 * (1.0 - depth_score)))
            out.append(Evidence("retargeting-failure", "execute",
                                "the plan keeps the constraints in keypoint space, so the failure happened between "
                                "the plan and the robot, or in what the constraints ask", 0.35 * (1.0 - depth_score)))
    xi0 = stored.get("retarget")
    if xi0 is not None and np.size(xi0.fit_residual):
        res = np.asarray(xi0.fit_residual, dtype=np.float64)
        res = np.where(np.isfinite(res), res, 0.0)  # a frame with no fit has no residual to judge
        worst = float(res.max())
        if worst > FIT_RESIDUAL_BAD:
            ts = tuple(int(t) for t in np.flatnonzero(res > 0.5 * worst))
            out.append(Evidence("retargeting-failure", "retarget",
                                f"rigid-fit residual {worst * 1000:.0f} mm at t={format_runs(ts)}", 0.4, timesteps=ts))
    return out


def triage(stored: StoredTrial) -> Triage:
    """The suggested failure mode of one stored trial (see the module docstring)."""
    outcome = _outcome(stored)
    if outcome in ("success", "not-run"):
        words = "the trial succeeded" if outcome == "success" else "the trial has not reached selection"
        return Triage(stored.label, outcome, None, 1.0 if outcome == "success" else 0.0, (), {}, words)
    kp = stored.get("keypoints")
    lifted = stored.get("depth")
    motions = {tr.rollout: object_motion(tr, kp) for tr in (lifted.tracks if lifted is not None else ())} \
        if kp is not None else {}
    ev = _depth_rules(stored)
    depth_score = max((e.score for e in ev), default=0.0)
    ev += _referring_rules(stored, motions)
    ev += _video_rules(stored, motions, depth_score)
    ev += _retarget_rules(stored, outcome, depth_score)
    scores = {m: 0.0 for m in MODES}
    for e in ev:
        scores[e.mode] = max(scores[e.mode], e.score)
    scores["other"] = max(scores["other"], OTHER_SCORE)
    ranked = sorted(MODES, key=lambda m: (-scores[m], MODES.index(m)))
    top, second = ranked[0], ranked[1]
    conf = scores[top] * (1.0 - 0.5 * scores[second] / scores[top]) if scores[top] > 0 else 0.0
    ev_sorted = sorted(ev, key=lambda e: (e.mode != top, -e.score))
    head = next((e.text for e in ev_sorted if e.mode == top), "no stage shows a known failure signature")
    return Triage(stored.label, outcome, top, round(float(conf), 3), tuple(ev_sorted),
                  {m: round(float(s), 3) for m, s in scores.items()}, f"{top}: {head}")
