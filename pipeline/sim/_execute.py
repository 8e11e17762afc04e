"""Kinematic execution of a gripper trajectory in the tabletop world, and each task's success check.

The check reads only the world state the execution leaves (never a constraint program). Every
threshold is in `SUCCESS_THRESHOLDS` (docs/tasks.md has the same table).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.core.types import Verdict
from pipeline.sim import _geometry as geo
from pipeline.sim import _motion as mo
from pipeline.sim._render import GRIPPER_OPEN, gripper_boxes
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


def _points(world: WorldSpec) -> list[np.ndarray]:
    return [o.local_points() for o in world.objects]


def _penetration_into(world: WorldSpec, m: int, T: np.ndarray, pts_world: np.ndarray) -> float:
    """Deepest penetration (m) of world points into object m at pose T (tubes: wall and floor)."""
    loc = geo.apply(geo.inv_pose(T), pts_world)
    return max(float(geo.penetration(p.kind, p.size, loc - np.array(p.offset)).max()) for p in world.objects[m].parts)


def _gripper_points(T_ee: np.ndarray, width: float) -> np.ndarray:
    pts = []
    for Tb, size in gripper_boxes(T_ee, width)[:3]:
        pts.append(geo.apply(Tb, geo.part_samples("box", size, spacing=0.008)))
    return np.concatenate(pts)


def _clearance_to_cylinder(pts: np.ndarray, T: np.ndarray, r: float, h: float) -> float:
    """Smallest distance (m) from points to a solid upright cylinder (negative inside)."""
    loc = geo.apply(geo.inv_pose(T), pts)
    rho = np.hypot(loc[:, 0], loc[:, 1])
    dr = rho - r
    dz = np.maximum(loc[:, 2] - h, -loc[:, 2])
    outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
    inside = np.maximum(dr, dz)
    return float(np.where((dr > 0) | (dz > 0), outside, inside).min())


def execute(world: WorldSpec, T_world_ee: np.ndarray, T_world_grasp: np.ndarray, grasp_object: str) -> tuple[Verdict, dict[str, Any]]:
    """Run a gripper trajectory in the world and judge the trial.

    Args:
        world: the scene.
        T_world_ee: (T, 4, 4) gripper TCP poses (x closing, z approach).
        T_world_grasp: (4, 4) the grasp the trajectory was planned with.
        grasp_object: name of the object to grasp.

    Returns:
        (Verdict(source="kinematic-sim"), execution record with per-step object poses and contacts).
    """
    T_world_ee = np.asarray(T_world_ee, dtype=np.float64)
    T_world_grasp = np.asarray(T_world_grasp, dtype=np.float64)
    if T_world_ee.ndim != 3 or T_world_ee.shape[1:] != (4, 4) or len(T_world_ee) < 1:
        raise ValueError(f"execute: T_world_ee should have shape (T, 4, 4), got {T_world_ee.shape}.")
    if T_world_grasp.shape != (4, 4):
        raise ValueError(f"execute: T_world_grasp should have shape (4, 4), got {T_world_grasp.shape}.")
    g = world.index(grasp_object)
    task = world.task
    T = len(T_world_ee)
    M = len(world.objects)
    poses = world.initial_poses().copy()
    hist = np.zeros((T, M, 4, 4))
    pts_local = _points(world)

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

    arm_deg = np.full(T, np.nan)
    theta = np.radians(world.params["arm_open_deg"]) if task == "press" else 0.0
    b_base = world.index("stapler_base") if task == "press" else -1
    a_arm = world.index("stapler_arm") if task == "press" else -1
    hp = mo.head_points(world) if task == "hammer" else None
    blk = world.index("block") if task == "hammer" else -1
    contacts: list[dict[str, Any]] = []
    worst: dict[tuple[str, str], float] = {}
    min_bottle = np.inf
    T_rel = None
    for t in range(T):
        if attached and t >= t_close:
            if T_rel is None:
                T_rel = geo.inv_pose(T_world_ee[t_close]) @ poses[g]
            prev_g = poses[g].copy()
            poses[g] = T_world_ee[t] @ T_rel
            if task == "hammer" and grasp_object == "hammer":
                poses[blk], push = mo.push_block(poses[blk], world.obj("block").parts[0].size,
                                                 geo.apply(prev_g, hp), geo.apply(poses[g], hp))
                if push > 0:
                    contacts.append({"t": t, "kind": "push", "a": "hammer", "b": "block", "distance": push})
        if task == "press":
            # The arm rides on the base; the TCP pushes it down when it is below the arm's top.
            theta, touching = mo.arm_angle_pushed(world, poses[b_base], theta, T_world_ee[t, :3, 3])
            poses[a_arm] = arm_pose(poses[b_base], world.params["hinge_base"], theta)
            arm_deg[t] = np.degrees(theta)
        # Contacts: the carried object and the gripper against everything else.
        w = float(width) if attached and t >= t_close else GRIPPER_OPEN
        gp = _gripper_points(T_world_ee[t], w)
        carried = geo.apply(poses[g], pts_local[g]) if attached and t >= t_close else None
        for m in range(M):
            if articulated and m in (a_arm, b_base):
                continue
            for who, P in (("gripper", gp), (world.objects[g].name, carried)):
                if P is None or (who != "gripper" and m == g) or (who == "gripper" and m == g and attached):
                    continue
                d = _penetration_into(world, m, poses[m], P)
                if d > 0.002:
                    key = (who, world.objects[m].name)
                    if d > worst.get(key, 0.0):
                        worst[key] = d
        if task == "place-securely":
            bt = world.index("bottle")
            allp = gp if carried is None else np.concatenate([gp, carried])
            min_bottle = min(min_bottle, _clearance_to_cylinder(allp, poses[bt], world.params["bottle_radius"],
                                                                world.params["bottle_height"]))
        hist[t] = poses
    for (a, b), d in sorted(worst.items()):
        contacts.append({"kind": "penetration", "a": a, "b": b, "max_depth": d})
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
    }
    if task == "press":
        record["arm_angle_deg"] = arm_deg
    if task == "place-securely":
        record["min_bottle_clearance"] = float(min_bottle)
    verdict = _judge(world, hist, poses, record)
    return verdict, record


def _judge(world: WorldSpec, hist: np.ndarray, final: np.ndarray, record: dict[str, Any]) -> Verdict:
    task = world.task
    th = SUCCESS_THRESHOLDS[task]
    P0 = world.initial_poses()
    det: dict[str, Any] = {"thresholds": th}
    checks: list[tuple[bool, str]] = []
    if not record["grasp"]["attached"] and not (task == "press" and record["grasp"]["object"] == "stapler_arm"):
        checks.append((False, f"no grasp: {record['grasp']['why']}"))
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
