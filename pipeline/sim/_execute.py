"""Kinematic execution of a gripper trajectory in the tabletop world, and each task's success check.

The motion is sampled at the controller's servo period and its contacts checked at every sample
(`pipeline.sim._contact`). The check reads only the world state the execution leaves (never a constraint
program). Every threshold is in `SUCCESS_THRESHOLDS` and `MAX_PENETRATION_M` (docs/tasks.md has the same
table).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.core.config import SERVO_PERIOD_S
from pipeline.core.types import Verdict
from pipeline.sim import _geometry as geo
from pipeline.sim import _motion as mo
from pipeline.sim._contact import ContactProbe, gripper_points_tcp, sample_motion
from pipeline.sim._render import GRIPPER_OPEN
from pipeline.sim._script import releases
from pipeline.sim._world import WorldSpec, arm_pose

SUCCESS_THRESHOLDS: dict[str, dict[str, float]] = {
    "stack": {"max_xy_offset_m": 0.02, "max_height_gap_m": 0.01, "max_tilt_deg": 10.0, "max_red_moved_m": 0.02},
    "press": {"max_arm_angle_deg": 3.0, "max_base_moved_m": 0.01},
    "hammer": {"min_block_displacement_m": 0.03},
    "place-securely": {"max_target_offset_m": 0.025, "max_height_above_table_m": 0.005, "max_tilt_deg": 10.0,
                       "min_bottle_clearance_m": 0.005, "max_bottle_moved_m": 0.005},
    "open-lid": {"min_lid_displacement_m": 0.06, "max_lid_penetration_m": 0.002},
    "pour": {"min_tilt_deg": 70.0, "mouth_within_bowl_radius": 1.0, "min_mouth_above_rim_m": 0.0},
}

# A gripper (fingers, palm) or a carried object deeper than this inside another object or the table, at
# any servo sample of the motion, fails the trial (docs/tasks.md); shallower contacts are resting or grazing.
MAX_PENETRATION_M = 0.005
REPORT_PENETRATION_M = 0.002  # shallower contacts are not recorded

GRASP_INFLATE = 0.01  # the TCP may be this far outside the object and still hold it
MAX_GRASP_WIDTH = 0.085  # the gripper's stroke
REACH_POS_TOL = 0.02  # the fingers close at the first step this close to the grasp pose...
REACH_ROT_TOL_DEG = 20.0  # ...and this well aligned with it


def grasp_holds(world: WorldSpec, name: str, T_world_grasp: np.ndarray, T_obj: np.ndarray | None = None) -> tuple[bool, float, str]:
    """Whether a grasp at `T_world_grasp` holds object `name`; (holds, width across the fingers, why)."""
    o = world.obj(name)
    T_obj = o.pose if T_obj is None else T_obj
    Tinv = geo.inv_pose(T_obj)
    tcp = geo.apply(Tinv, T_world_grasp[:3, 3][None])[0]
    x = T_obj[:3, :3].T @ T_world_grasp[:3, 0]
    inside = max(float(geo.penetration(p.kind, p.size, tcp - np.array(p.offset), solid_tube=True)[0]) for p in o.parts)
    if inside < -GRASP_INFLATE:
        return False, float("nan"), f"the TCP is {(-inside) * 100:.1f} cm outside {name}"
    spans = [geo.line_span(p.kind, p.size, tcp - np.array(p.offset), x) for p in o.parts]
    spans = sorted(sp for sp in spans if sp is not None)
    if not spans:
        return False, float("nan"), f"the fingers' closing line misses {name}"
    lo, hi = spans[0]
    merged = []
    for a, b in spans[1:]:
        if a <= hi + 1e-4:
            hi = max(hi, b)
        else:
            merged.append((lo, hi))
            lo, hi = a, b
    merged.append((lo, hi))
    lo, hi = min(merged, key=lambda ab: 0.0 if ab[0] <= 0.0 <= ab[1] else min(abs(ab[0]), abs(ab[1])))
    width = hi - lo
    if width > MAX_GRASP_WIDTH:
        return False, width, f"{name} is {width * 100:.1f} cm across the fingers (max {MAX_GRASP_WIDTH * 100:.1f} cm)"
    return True, width, f"holds {name} ({width * 100:.1f} cm across the fingers)"


def _penetration_into(world: WorldSpec, m: int, T: np.ndarray, pts_world: np.ndarray) -> float:
    """Deepest penetration (m) of world points into object m at pose T (tubes: wall and floor)."""
    loc = geo.apply(geo.inv_pose(T), pts_world)
    return max(float(geo.penetration(p.kind, p.size, loc - np.array(p.offset)).max()) for p in world.objects[m].parts)


def _clearance_to_cylinder(pts: np.ndarray, T: np.ndarray, r: float, h: float) -> float:
    """Smallest distance (m) from points to a solid upright cylinder (negative inside)."""
    loc = geo.apply(geo.inv_pose(T), pts)
    rho = np.hypot(loc[:, 0], loc[:, 1])
    dr = rho - r
    dz = np.maximum(loc[:, 2] - h, -loc[:, 2])
    outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
    inside = np.maximum(dr, dz)
    return float(np.where((dr > 0) | (dz > 0), outside, inside).min())


def _note_depth(worst: dict[tuple[str, str], dict[str, float]], key: tuple[str, str], depth: float, t: float,
                pose: float) -> None:
    """Keep, per pair of bodies, the deepest penetration, its time (and fractional pose index) and the first
    time it passed the limit."""
    if depth <= REPORT_PENETRATION_M:
        return
    w = worst.setdefault(key, {"max_depth": depth, "t_s": t, "pose": pose, "first_over_t_s": float("nan")})
    if depth > w["max_depth"]:
        w["max_depth"], w["t_s"], w["pose"] = depth, t, pose
    if depth > MAX_PENETRATION_M and not np.isfinite(w["first_over_t_s"]):
        w["first_over_t_s"] = t


def execute(world: WorldSpec, T_world_ee: np.ndarray, T_world_grasp: np.ndarray, grasp_object: str, *,
            t_s: np.ndarray | None = None, servo_period_s: float = SERVO_PERIOD_S) -> tuple[Verdict, dict[str, Any]]:
    """Run a gripper trajectory in the world and judge the trial, with contacts checked along the motion.

    The motion is sampled at the controller's servo period (`servo_period_s`, the Nova 2 ServoJ period):
    between consecutive poses the TCP position is interpolated linearly and its rotation by slerp
    (`pipeline.sim._contact.sample_motion`). The time between poses is the trajectory's own timing when it
    has one (`t_s`: the controller's executed stream passes its feedback times); the poses of a
    `Trajectory` carry none, so they get a constant rate, the fastest at which no point of the fingers,
    the palm or the object to be grasped (held as planned) moves faster than the controller's TCP speed
    limit (`TCP_SPEED_MAX_M_S`), since the robot follows a speed-limited plan, not the video's frame rate;
    no gripper point then moves much more than 7.5 mm between two samples. The contact models (the stapler arm,
    the hammer's push) and the contact check run at every sample; `object_poses` keeps the poses' steps.

    A penetration deeper than `MAX_PENETRATION_M` of the fingers and palm, or of the carried object, into
    another object or the table fails the trial, with the two bodies, the depth and the time in the reason.
    The grasped object is exempt from the gripper's check once it is held, and so is the pushed stapler arm.

    Args:
        world: the scene.
        T_world_ee: (T, 4, 4) gripper TCP poses (x closing, z approach).
        T_world_grasp: (4, 4) the grasp the trajectory was planned with.
        grasp_object: name of the object to grasp.
        t_s: (T,) strictly increasing times of the poses, seconds; None = the constant rate above.
        servo_period_s: the sampling period of the motion.

    Returns:
        (Verdict(source="kinematic-sim"), execution record with per-step object poses and contacts).
    """
    T_world_ee = np.asarray(T_world_ee, dtype=np.float64)
    T_world_grasp = np.asarray(T_world_grasp, dtype=np.float64)
    if T_world_ee.ndim != 3 or T_world_ee.shape[1:] != (4, 4) or len(T_world_ee) < 1:
        raise ValueError(f"execute: T_world_ee should have shape (T, 4, 4), got {T_world_ee.shape}.")
    if T_world_grasp.shape != (4, 4):
        raise ValueError(f"execute: T_world_grasp should have shape (4, 4), got {T_world_grasp.shape}.")
    if not servo_period_s > 0:
        raise ValueError(f"execute: servo_period_s should be > 0, got {servo_period_s}")
    g = world.index(grasp_object)
    task = world.task
    T = len(T_world_ee)
    M = len(world.objects)
    poses = world.initial_poses().copy()
    hist = np.zeros((T, M, 4, 4))
    probe = ContactProbe(world)

    articulated = task == "press" and grasp_object == "stapler_arm"
    holds, width, why = (False, float("nan"), "the stapler arm is pushed, not held") if articulated else \
        grasp_holds(world, grasp_object, T_world_grasp)
    err_p = np.linalg.norm(T_world_ee[:, :3, 3] - T_world_grasp[:3, 3], axis=1)
    err_r = np.array([geo.rotation_angle_deg(T_world_grasp[:3, :3], R) for R in T_world_ee[:, :3, :3]])
    reached = np.flatnonzero((err_p <= REACH_POS_TOL) & (err_r <= REACH_ROT_TOL_DEG))
    t_close = -1
    if len(reached):  # the best-aligned step of the first run of steps that reach the grasp
        run = reached[: int(np.argmax(np.diff(np.concatenate([reached, [reached[-1] + 2]])) > 1)) + 1]
        t_close = int(run[np.argmin(err_p[run])])
    attached = holds and t_close >= 0 and not articulated
    if holds and t_close < 0:
        why = f"the trajectory never comes within {REACH_POS_TOL * 100:.0f} cm / {REACH_ROT_TOL_DEG:.0f} deg of the grasp"

    held_tcp = geo.apply(geo.inv_pose(T_world_grasp), probe.points(g, poses[g]))
    motion = sample_motion(T_world_ee, t_s=t_s, servo_period_s=servo_period_s,
                           points_tcp=np.concatenate([gripper_points_tcp(GRIPPER_OPEN), held_tcp]))
    s_close = int(motion.pose_sample[t_close]) if attached else len(motion.t_s)
    pose_of_sample = np.full(len(motion.t_s), -1)
    pose_of_sample[motion.pose_sample] = np.arange(T)
    frac_pose = np.interp(motion.t_s, motion.pose_t_s, np.arange(T, dtype=np.float64))

    arm_deg = np.full(T, np.nan)
    theta = np.radians(world.params["arm_open_deg"]) if task == "press" else 0.0
    b_base = world.index("stapler_base") if task == "press" else -1
    a_arm = world.index("stapler_arm") if task == "press" else -1
    hp = mo.head_points(world) if task == "hammer" else None
    blk = world.index("block") if task == "hammer" else -1
    bt = world.index("bottle") if task == "place-securely" else -1
    name_g = world.objects[g].name
    contacts: list[dict[str, Any]] = []
    worst: dict[tuple[str, str], dict[str, float]] = {}
    min_bottle = np.inf
    T_rel = None
    for s, ee in enumerate(motion.T_world_ee):
        ts, fp = float(motion.t_s[s]), float(frac_pose[s])
        carrying = s >= s_close
        if carrying:
            if T_rel is None:
                T_rel = geo.inv_pose(ee) @ poses[g]
            prev_g = poses[g].copy()
            poses[g] = ee @ T_rel
            if task == "hammer" and grasp_object == "hammer":
                poses[blk], push = mo.push_block(poses[blk], world.obj("block").parts[0].size,
                                                 geo.apply(prev_g, hp), geo.apply(poses[g], hp))
                if push > 0:
                    contacts.append({"t": int(motion.segment[s]), "t_s": ts, "kind": "push", "a": "hammer",
                                     "b": "block", "distance": push})
        if task == "press":
            # The arm rides on the base; the TCP pushes it down when it is below the arm's top.
            theta, _ = mo.arm_angle_pushed(world, poses[b_base], theta, ee[:3, 3])
            poses[a_arm] = arm_pose(poses[b_base], world.params["hinge_base"], theta)
        # Contacts: the fingers and palm, and the carried object, against every other body and the table.
        w = float(width) if carrying else GRIPPER_OPEN
        gp = probe.gripper_points(ee, w)
        _note_depth(worst, ("gripper", "table"), probe.into_table(gp), ts, fp)
        carried = probe.points(g, poses[g]) if carrying else None
        if carried is not None:
            _note_depth(worst, (name_g, "table"), probe.into_table(carried), ts, fp)
        for m in range(M):
            if articulated and m == a_arm:
                continue  # the pushed arm: its contact model is the push
            if m != g or not attached:
                _note_depth(worst, ("gripper", world.objects[m].name), probe.gripper_object(ee, w, m, poses[m]), ts, fp)
            if carried is not None and m != g:
                _note_depth(worst, (name_g, world.objects[m].name), probe.object_object(g, poses[g], m, poses[m]),
                            ts, fp)
        if task == "place-securely":
            allp = gp if carried is None else np.concatenate([gp, carried])
            min_bottle = min(min_bottle, _clearance_to_cylinder(allp, poses[bt], world.params["bottle_radius"],
                                                                world.params["bottle_height"]))
        k = pose_of_sample[s]
        if k >= 0:
            hist[k] = poses
            if task == "press":
                arm_deg[k] = np.degrees(theta)
    for (a, b), d in sorted(worst.items()):
        contacts.append({"kind": "penetration", "a": a, "b": b, **d})
    released = bool(attached and releases(task))
    if released:
        poses[g] = mo.settle(world, poses, g)
    record: dict[str, Any] = {
        "object_names": list(world.object_names),
        "object_poses": hist,
        "final_poses": poses.copy(),
        "grasp": {"object": grasp_object, "holds": bool(holds), "width": float(width), "why": why,
                  "t_close": t_close, "attached": bool(attached)},
        "released": released,
        "contacts": contacts,
        "motion": {"timing": motion.timing, "servo_period_s": motion.servo_period_s,
                   "pose_period_s": motion.pose_period_s, "samples": len(motion.t_s),
                   "t_pose_s": motion.pose_t_s.copy()},
    }
    if task == "press":
        record["arm_angle_deg"] = arm_deg
    if task == "place-securely":
        record["min_bottle_clearance"] = float(min_bottle)
    verdict = _judge(world, hist, poses, record)
    return verdict, record


def _body(name: str) -> str:
    return f"the {name}" if name in ("gripper", "table") else name


def _penetration_text(c: dict[str, Any]) -> str:
    """E.g. "the gripper enters red_block by 12 mm at t=1.23 s (pose 17.4)"."""
    return (f"{_body(c['a'])} enters {_body(c['b'])} by {c['max_depth'] * 1000:.0f} mm at t={c['t_s']:.2f} s"
            f" (pose {c['pose']:.1f})")


def _penetration_checks(record: dict[str, Any]) -> list[tuple[bool, str]]:
    """One failed check per pair of bodies that went deeper than MAX_PENETRATION_M, else one passed check."""
    pens = [c for c in record["contacts"] if c["kind"] == "penetration"]
    over = sorted((c for c in pens if c["max_depth"] > MAX_PENETRATION_M), key=lambda c: c["t_s"])
    if over:
        return [(False, _penetration_text(c)) for c in over]
    deepest = max(pens, key=lambda c: c["max_depth"], default=None)
    text = (f"nothing enters another body by more than {MAX_PENETRATION_M * 1000:.0f} mm"
            + (f" (deepest {deepest['max_depth'] * 1000:.1f} mm, {deepest['a']} into {deepest['b']})" if deepest else ""))
    return [(True, text)]


def _judge(world: WorldSpec, hist: np.ndarray, final: np.ndarray, record: dict[str, Any]) -> Verdict:
    task = world.task
    th = SUCCESS_THRESHOLDS[task]
    P0 = world.initial_poses()
    det: dict[str, Any] = {"thresholds": th}
    checks: list[tuple[bool, str]] = []
    if not record["grasp"]["attached"] and not (task == "press" and record["grasp"]["object"] == "stapler_arm"):
        checks.append((False, f"no grasp: {record['grasp']['why']}"))
    checks += _penetration_checks(record)
    det["max_penetration_m"] = MAX_PENETRATION_M
    if task == "stack":
        g, r = world.index("green_block"), world.index("red_block")
        cg = geo.apply(final[g], np.array([[0, 0, world.objects[g].height() / 2]]))[0]
        cr = geo.apply(final[r], np.array([[0, 0, world.objects[r].height() / 2]]))[0]
        xy = float(np.linalg.norm(cg[:2] - cr[:2]))
        gap = float(mo.lowest_z(world, g, final[g]) - (final[r][2, 3] + world.objects[r].height()))
        tilt = geo.tilt_deg(final[g])
        red_moved = float(np.linalg.norm(final[r][:3, 3] - P0[r][:3, 3]))
        det.update(xy_offset_m=xy, height_gap_m=gap, tilt_deg=tilt, red_moved_m=red_moved)
        checks += [(xy <= th["max_xy_offset_m"], f"green centred over red within {xy * 100:.1f} cm"),
                   (abs(gap) <= th["max_height_gap_m"], f"green bottom {gap * 100:+.1f} cm from red top"),
                   (tilt <= th["max_tilt_deg"], f"green tilted {tilt:.1f} deg"),
                   (red_moved <= th["max_red_moved_m"], f"red moved {red_moved * 100:.1f} cm")]
    elif task == "press":
        ang = record["arm_angle_deg"]
        lo = float(np.nanmin(ang))
        b = world.index("stapler_base")
        moved = float(np.linalg.norm(final[b][:3, 3] - P0[b][:3, 3]))
        det.update(min_arm_angle_deg=lo, base_moved_m=moved)
        checks += [(lo <= th["max_arm_angle_deg"], f"arm pressed to {lo:.1f} deg from closed"),
                   (moved <= th["max_base_moved_m"], f"base moved {moved * 100:.1f} cm")]
    elif task == "hammer":
        b = world.index("block")
        disp = float(np.linalg.norm(final[b][:2, 3] - P0[b][:2, 3]))
        struck = sum(c.get("distance", 0.0) for c in record["contacts"] if c["kind"] == "push")
        det.update(block_displacement_m=disp, pushed_by_hammer_m=float(struck))
        checks += [(disp >= th["min_block_displacement_m"], f"block displaced {disp * 100:.1f} cm"),
                   (struck > 0.0, f"the hammer pushed the block {struck * 100:.1f} cm")]
    elif task == "place-securely":
        b, bt = world.index("block"), world.index("bottle")
        off = float(np.linalg.norm(final[b][:2, 3] - np.array(world.params["target_xy"])))
        height = float(mo.lowest_z(world, b, final[b]))
        tilt = geo.tilt_deg(final[b])
        clear = record["min_bottle_clearance"]
        moved = float(np.linalg.norm(final[bt][:3, 3] - P0[bt][:3, 3]))
        det.update(target_offset_m=off, height_above_table_m=height, tilt_deg=tilt, min_bottle_clearance_m=clear,
                   bottle_moved_m=moved)
        checks += [(off <= th["max_target_offset_m"], f"block {off * 100:.1f} cm from the target"),
                   (abs(height) <= th["max_height_above_table_m"], f"block bottom {height * 100:.1f} cm above the table"),
                   (tilt <= th["max_tilt_deg"], f"block tilted {tilt:.1f} deg"),
                   (clear >= th["min_bottle_clearance_m"], f"closest approach to the bottle {clear * 100:.1f} cm"),
                   (moved <= th["max_bottle_moved_m"], f"bottle moved {moved * 100:.1f} cm")]
    elif task == "open-lid":
        lid, ct = world.index("lid"), world.index("container")
        disp = float(np.linalg.norm(final[lid][:3, 3] - np.array(world.params["seat"])))
        pen = _penetration_into(world, ct, final[ct], geo.apply(final[lid], world.objects[lid].local_points()))
        pen = max(pen, 0.0)
        det.update(lid_displacement_m=disp, lid_penetration_m=pen)
        checks += [(disp >= th["min_lid_displacement_m"], f"lid moved {disp * 100:.1f} cm from its seat"),
                   (pen <= th["max_lid_penetration_m"], f"lid {pen * 100:.1f} cm inside the container")]
    elif task == "pour":
        cp, bw = world.index("cup"), world.index("bowl")
        mouth = np.array(world.params["mouth_local"])
        rb, hb = world.params["bowl_radius"], world.params["bowl_height"]
        best = None
        for t in range(len(hist)):
            Tc = hist[t, cp]
            m = geo.apply(Tc, mouth[None])[0]
            tilt = geo.tilt_deg(Tc)
            dxy = float(np.linalg.norm(m[:2] - hist[t, bw][:2, 3]))
            above = float(m[2] - (hist[t, bw][2, 3] + hb))
            ok = tilt >= th["min_tilt_deg"] and dxy <= rb * th["mouth_within_bowl_radius"] and above > th["min_mouth_above_rim_m"]
            score = (ok, tilt)
            if best is None or score > best[0]:
                best = (score, t, tilt, dxy, above)
        (_, t_best, tilt, dxy, above) = best
        det.update(step=int(t_best), tilt_deg=tilt, mouth_xy_from_bowl_m=dxy, mouth_above_rim_m=above, bowl_radius_m=rb)
        checks += [(tilt >= th["min_tilt_deg"], f"cup tilted {tilt:.0f} deg"),
                   (dxy <= rb * th["mouth_within_bowl_radius"], f"mouth {dxy * 100:.1f} cm from the bowl axis (radius {rb * 100:.1f} cm)"),
                   (above > th["min_mouth_above_rim_m"], f"mouth {above * 100:+.1f} cm above the rim")]
    success = all(ok for ok, _ in checks)
    failed = [text for ok, text in checks if not ok]
    reason = ("success: " + "; ".join(text for _, text in checks)) if success else ("failed: " + "; ".join(failed))
    det["checks"] = [{"passed": bool(ok), "text": text} for ok, text in checks]
    return Verdict(success=bool(success), source="kinematic-sim", details=det, reason=reason)
