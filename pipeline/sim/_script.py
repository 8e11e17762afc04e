"""Scripted rollouts: each task's object motion with random variation (built from `_primitives`), and
the injected defects (docs/tasks.md)."""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.sim import _geometry as geo
from pipeline.sim import _motion as mo
from pipeline.sim import _primitives as pr
from pipeline.sim._primitives import APPROACH_HEIGHT, DOWN, Motion
from pipeline.sim._render import GRIPPER_OPEN
from pipeline.sim._world import WorldSpec, arm_pose

DEFECTS: tuple[str, ...] = ("deformation", "disappearance", "misplacement", "wrong-object", "teleport",
                            "interpenetration")
LABELS: tuple[str, ...] = ("clean",) + DEFECTS


# ----------------------------------------------------------------------------------------------
# A pick-carry-place script shared by stack, place-securely, open-lid and the wrong-object defect
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# Per task
# ----------------------------------------------------------------------------------------------


def _stack(world, s, tm, rng, label, prm):
    g, r = world.index("green_block"), world.index("red_block")
    P0 = world.initial_poses()
    lift = rng.uniform(0.09, 0.14)
    if label == "wrong-object":
        target = P0[g][:3, 3].copy()
        target[2] = pr.top(world, g)
        prm["moved_object"] = "red_block"
        return pr.pick_place(world, s, tm, rng, r, target, lift)
    xy = P0[r][:2, 3] + np.clip(rng.normal(0, 0.002, 2), -0.004, 0.004)
    z = pr.top(world, r)
    if label == "misplacement":
        off = pr.rand_dir(rng)[:2] * rng.uniform(0.045, 0.08)
        prm["offset"] = [float(v) for v in off]
        xy = xy + off
        z = pr.final_on_support(world, P0, g, xy)
    if label == "interpenetration":
        sink = rng.uniform(0.02, 0.035)
        prm["sink"] = float(sink)
        z -= sink
    return pr.pick_place(world, s, tm, rng, g, [xy[0], xy[1], z], lift)


def _place(world, s, tm, rng, label, prm):
    b, bt = world.index("block"), world.index("bottle")
    P0 = world.initial_poses()
    tx, ty = world.params["target_xy"]
    if label == "wrong-object":
        prm["moved_object"] = "bottle"
        return pr.pick_place(world, s, tm, rng, bt, [tx, ty, 0.0], rng.uniform(0.04, 0.07))
    xy = np.array([tx, ty]) + np.clip(rng.normal(0, 0.002, 2), -0.004, 0.004)
    if label == "misplacement":
        off = pr.rand_dir(rng)[:2] * rng.uniform(0.05, 0.08)
        prm["offset"] = [float(v) for v in off]
        xy = xy + off
    start = P0[b][:3, 3]
    c = P0[bt][:2, 3]
    h_bottle = world.params["bottle_height"]
    if label == "interpenetration":
        prm["path"] = "through the bottle"
        return pr.pick_place(world, s, tm, rng, b, [xy[0], xy[1], 0.0], 0.03)
    if rng.uniform() < 0.4:
        prm["path"] = "over"
        return pr.pick_place(world, s, tm, rng, b, [xy[0], xy[1], 0.0], h_bottle + rng.uniform(0.04, 0.06))
    prm["path"] = "around"
    lift = rng.uniform(0.04, 0.07)
    a0 = np.arctan2(*(start[:2] - c)[::-1])
    a1 = np.arctan2(*(xy - c)[::-1])
    side = 1.0 if rng.uniform() < 0.5 else -1.0
    da = (a1 - a0) % (2 * np.pi)
    if side < 0:
        da -= 2 * np.pi
    r_min = world.params["bottle_radius"] + 0.028 + 0.015 + 0.03
    r0, r1 = np.linalg.norm(start[:2] - c), np.linalg.norm(xy - c)
    us = np.linspace(0.0, 1.0, 25)[1:-1]
    rad = (1 - us) * r0 + us * r1
    rad = np.minimum(rad, r_min + (rad - r_min) * np.abs(2 * us - 1) ** 2)
    via = [[c[0] + R * np.cos(a0 + u * da), c[1] + R * np.sin(a0 + u * da), lift] for u, R in zip(us, rad)]
    return pr.pick_place(world, s, tm, rng, b, [xy[0], xy[1], 0.0], lift, via=via)


def _open_lid(world, s, tm, rng, label, prm):
    lid, ct = world.index("lid"), world.index("container")
    P0 = world.initial_poses()
    seat = np.array(world.params["seat"])
    lift = seat[2] + rng.uniform(0.05, 0.08)
    phi = (np.pi / 2 if rng.uniform() < 0.5 else -np.pi / 2) + rng.uniform(-0.6, 0.6)
    prm["direction_deg"] = float(np.degrees(phi))
    u = np.array([np.cos(phi), np.sin(phi)])
    dist = rng.uniform(0.11, 0.15)
    if label == "wrong-object":
        prm["moved_object"] = "container"
        T0 = P0[ct]
        dest = T0[:3, 3] + np.array([u[0], u[1], 0.0]) * rng.uniform(0.08, 0.12)
        pts = [T0[:3, 3], T0[:3, 3] + [0, 0, rng.uniform(0.05, 0.08)], dest + [0, 0, 0.06], dest]
        T_grasp = pr.grasp_top(P0[lid], world.objects[lid].height(), 0.011)
        T_grasp_c = T_grasp  # the hand holds the knob, the whole container comes along
        return pr.carry(world, s, tm, ct, T_grasp_c, 0.026, pr.legs(pts), T0[:3, :3], True, riders=(lid,))
    if label == "misplacement":
        dist = rng.uniform(0.015, 0.03)
        prm["distance"] = float(dist)
    xy = seat[:2] + u * dist
    z = pr.final_on_support(world, P0, lid, xy)
    T0 = P0[lid]
    T_grasp = pr.grasp_top(T0, world.objects[lid].height(), 0.011)
    R_f = geo.rot_z(np.radians(rng.uniform(-10, 10))) @ T0[:3, :3]
    if label == "interpenetration":
        sink = rng.uniform(0.03, 0.05)
        prm["sink"] = float(sink)
        pts = [seat, seat - [0, 0, sink], [xy[0], xy[1], seat[2] - sink], [xy[0], xy[1], z]]
    else:
        pts = [seat, [seat[0], seat[1], lift], [xy[0], xy[1], max(lift, z + 0.02)], [xy[0], xy[1], z]]
    return pr.carry(world, s, tm, lid, T_grasp, 0.026, pr.legs(pts), R_f, True)


def _press(world, s, tm, rng, label, prm):
    b, a = world.index("stapler_base"), world.index("stapler_arm")
    P0 = world.initial_poses()
    Tb = P0[b]
    La = world.params["arm_length"]
    th0 = np.radians(world.params["arm_open_deg"])
    if label == "wrong-object":
        prm["moved_object"] = "stapler_base"
        T_grasp = geo.pose(geo.rot_z(np.arctan2(Tb[1, 1], Tb[0, 1])) @ DOWN,
                           geo.apply(Tb, np.array([[0.045, 0.0, 0.012]]))[0])
        dest = Tb[:3, 3] + pr.rand_dir(rng) * rng.uniform(0.07, 0.1)
        pts = [Tb[:3, 3], Tb[:3, 3] + [0, 0, rng.uniform(0.04, 0.06)], dest + [0, 0, 0.05], dest]
        return pr.carry(world, s, tm, b, T_grasp, 0.042, pr.legs(pts), Tb[:3, :3], True, riders=(a,))
    th_f = np.radians(rng.uniform(0.0, 1.2))
    if label == "misplacement":
        th_f = np.radians(rng.uniform(9.0, 14.0))
    if label == "interpenetration":
        th_f = -np.radians(rng.uniform(8.0, 14.0))
    prm["final_angle_deg"] = float(np.degrees(th_f))
    along = rng.uniform(0.72, 0.88) * La
    s_c = rng.uniform(0.25, 0.33)
    s_p = rng.uniform(0.62, 0.72)
    u = mo.smooth((s - s_c) / (s_p - s_c))
    theta = th0 + (th_f - th0) * u
    poses = np.repeat(P0[:, None], len(s), axis=1)
    poses[a] = np.stack([arm_pose(Tb, world.params["hinge_base"], th) for th in theta])
    yaw = np.arctan2(Tb[1, 1], Tb[0, 1])  # closing axis across the arm (the base's y axis)
    R = geo.rot_z(yaw) @ DOWN
    tcp = np.stack([mo.arm_top_point(world, Tb, th, along) for th in theta])
    ee = np.repeat(geo.pose(R)[None], len(s), axis=0)
    ee[:, :3, 3] = tcp
    before = s < s_c
    ee[before, 2, 3] += APPROACH_HEIGHT * (1.0 - mo.smooth(s[before] / s_c)) ** 1.5
    w = np.full(len(s), 0.004)
    w[before] = GRIPPER_OPEN + (0.004 - GRIPPER_OPEN) * mo.smooth(s[before] / s_c)
    prm["contact_along"] = float(along)
    prm["t_grasp"] = int(np.searchsorted(s, s_c))  # first contact with the arm
    return poses, ee, w


def _hammer(world, s, tm, rng, label, prm):
    h, bk = world.index("hammer"), world.index("block")
    P0 = world.initial_poses()
    if label == "wrong-object":
        prm["moved_object"] = "block"
        d = np.array(world.params["strike_dir"])
        dest = P0[bk][:3, 3] + d * rng.uniform(0.05, 0.08)
        return pr.pick_place(world, s, tm, rng, bk, dest, rng.uniform(0.06, 0.09))
    T0 = P0[h]
    d = np.array(world.params["strike_dir"])
    perp = np.array([-d[1], d[0], 0.0])
    bT = P0[bk]
    sb = world.obj("block").parts[0].size[0]
    e_b = 0.5 * sb * (abs(d @ bT[:3, 0]) + abs(d @ bT[:3, 1]))
    e_h = world.params["head_size"][1] / 2
    c = bT[:3, 3].copy()
    if label == "misplacement":
        off = (1 if rng.uniform() < 0.5 else -1) * rng.uniform(0.065, 0.085)
        prm["lateral_offset"] = float(off)
        c = c + perp * off
    contact = c - d * (e_b + e_h)
    pre = contact - d * rng.uniform(0.03, 0.05)
    push = rng.uniform(0.05, 0.07)
    end = contact + d * push
    prm["planned_push"] = float(push)
    head = T0[:3, :3] @ np.array(world.params["head_local"])
    z_strike = 0.006
    lift = rng.uniform(0.06, 0.09)
    o0 = T0[:3, 3]
    o_pre = pre - head
    o_end = end - head
    cuts = pr.split(tm, [0.0, 0.22, 0.55, 0.72, 0.86], 0.86)
    R0 = T0[:3, :3]
    segs = [mo.Segment(cuts[0], cuts[1], mo.line(o0, [o0[0], o0[1], lift]), R0, R0),
            mo.Segment(cuts[1], cuts[2], mo.line([o0[0], o0[1], lift], [o_pre[0], o_pre[1], lift]), R0, R0),
            mo.Segment(cuts[2], cuts[3], mo.line([o_pre[0], o_pre[1], lift], [o_pre[0], o_pre[1], z_strike]), R0, R0),
            mo.Segment(cuts[3], cuts[4], mo.line([o_pre[0], o_pre[1], z_strike], [o_end[0], o_end[1], z_strike]), R0, R0)]
    prm["strike_start"] = float(cuts[3])
    P = mo.path_poses(s, T0, segs)
    poses = np.repeat(P0[:, None], len(s), axis=1)
    poses[h] = P
    T_grasp = geo.pose(geo.rot_z(np.arctan2(T0[1, 1], T0[0, 1])) @ DOWN, geo.apply(T0, np.array([[0.0, 0.0, 0.011]]))[0])
    ee, w = pr.gripper(s, tm, T_grasp, pr.carried_ee(P, T0, T_grasp), 0.024, release=False)
    return poses, ee, w


def _pour(world, s, tm, rng, label, prm):
    cp, bw = world.index("cup"), world.index("bowl")
    P0 = world.initial_poses()
    bowl_c = P0[bw][:3, 3]
    hb = world.params["bowl_height"]
    if label == "wrong-object":
        prm["moved_object"] = "bowl"
        to_cup = P0[cp][:3, 3] - bowl_c
        to_cup /= np.linalg.norm(to_cup)
        rim = bowl_c + to_cup * (world.params["bowl_radius"] + 0.0025)
        yaw = np.arctan2(to_cup[1], to_cup[0])
        T_grasp = geo.pose(geo.rot_z(yaw) @ DOWN, rim + [0, 0, hb - 0.012])
        dest = bowl_c + to_cup * rng.uniform(0.06, 0.09)
        pts = [bowl_c, bowl_c + [0, 0, rng.uniform(0.05, 0.08)], dest + [0, 0, 0.05], dest]
        return pr.carry(world, s, tm, bw, T_grasp, 0.005, pr.legs(pts), P0[bw][:3, :3], True)
    T0 = P0[cp]
    hc = world.params["mouth_local"][2]
    u = bowl_c - T0[:3, 3]
    u[2] = 0.0
    u /= np.linalg.norm(u)
    axis = np.cross([0.0, 0.0, 1.0], u)
    theta = np.radians(rng.uniform(100.0, 118.0))
    prm["tilt_deg"] = float(np.degrees(theta))
    mouth = bowl_c + np.concatenate([np.clip(rng.normal(0, 0.004, 2), -0.008, 0.008), [0.0]])
    mouth[2] = hb + rng.uniform(0.05, 0.06)
    if label == "misplacement":
        off = pr.rand_dir(rng) * rng.uniform(0.12, 0.16)
        prm["offset"] = [float(v) for v in off[:2]]
        mouth = mouth + off
    if label == "interpenetration":
        mouth[2] = hb - rng.uniform(0.035, 0.05)
        prm["mouth_below_rim"] = float(hb - mouth[2])
    R_f = geo.rot_axis(axis, theta) @ T0[:3, :3]
    o_f = mouth - R_f @ np.array([0.0, 0.0, hc])
    z_pre = rng.uniform(0.11, 0.14)
    o0 = T0[:3, 3]
    cuts = pr.split(tm, [0.0, 0.25, 0.6, 0.88], 0.88)
    R0 = T0[:3, :3]
    segs = [mo.Segment(cuts[0], cuts[1], mo.line(o0, [o0[0], o0[1], z_pre]), R0, R0),
            mo.Segment(cuts[1], cuts[2], mo.line([o0[0], o0[1], z_pre], [o_f[0], o_f[1], z_pre]), R0, R0),
            mo.Segment(cuts[2], cuts[3], mo.line([o_f[0], o_f[1], z_pre], o_f), R0, R_f)]
    P = mo.path_poses(s, T0, segs)
    poses = np.repeat(P0[:, None], len(s), axis=1)
    poses[cp] = P
    R_g = np.stack([axis, np.cross([0.0, 0.0, -1.0], axis), [0.0, 0.0, -1.0]], axis=1)
    T_grasp = geo.pose(R_g, o0 + [0, 0, hc - 0.015])
    ee, w = pr.gripper(s, tm, T_grasp, pr.carried_ee(P, T0, T_grasp), 2 * world.params["cup_radius"], release=False)
    return poses, ee, w


_TASKS = {"stack": _stack, "press": _press, "hammer": _hammer, "place-securely": _place,
          "open-lid": _open_lid, "pour": _pour}
_RELEASES = {"stack": True, "press": False, "hammer": False, "place-securely": True, "open-lid": True, "pour": False}


def releases(task: str) -> bool:
    """Whether the task ends by letting the object go (placement) or by holding it (tool use)."""
    return _RELEASES[task]


# ----------------------------------------------------------------------------------------------
# Defects applied after the task script
# ----------------------------------------------------------------------------------------------


def _moved(world: WorldSpec, poses: np.ndarray) -> int:
    """The object that moves the most (the one the gripper carries)."""
    disp = [np.abs(poses[m] - poses[m][0]).max() for m in range(len(world.objects))]
    return int(np.argmax(disp))


def _teleport(world, s, tm, rng, poses, ee, prm, mover):
    moving = np.flatnonzero(np.abs(poses[mover] - poses[mover][:1]).max(axis=(1, 2)) > 1e-6)
    if len(moving) < 3:
        return
    k = int(moving[len(moving) // 3] + rng.integers(0, max(1, len(moving) // 4)))
    task = world.task
    if task == "hammer":
        d = np.array(world.params["strike_dir"])
        jump = np.array([-d[1], d[0], 0.0]) * (1 if rng.uniform() < 0.5 else -1) * rng.uniform(0.07, 0.1)
        k = int(np.clip(k, 1, np.searchsorted(s, prm.get("strike_start", 1.0)) - 1))
    elif task == "open-lid":
        phi = np.radians(prm["direction_deg"])
        jump = np.array([np.cos(phi), np.sin(phi), 0.0]) * (1 if rng.uniform() < 0.5 else -1) * rng.uniform(0.10, 0.13)
    elif task == "pour":
        jump = pr.rand_dir(rng) * rng.uniform(0.12, 0.16)
    else:
        jump = pr.rand_dir(rng) * rng.uniform(0.07, 0.12)
    k = max(k, 1)
    prm.update({"frame": k, "jump": [float(v) for v in jump]})
    poses[mover, k:, :3, 3] += jump
    ee[k:, :3, 3] += jump
    if releases(task):
        others = {mover}
        for t in range(k, len(s)):
            low = mo.lowest_z(world, mover, poses[mover, t])
            sup = mo.support_below(world, poses[:, t], poses[mover, t, :2, 3], 10.0, others)
            if low < sup:
                poses[mover, t, 2, 3] += sup - low
                if s[t] < tm.s_release:
                    ee[t, 2, 3] += sup - low


def _drop_after_release(world, s, tm, poses, mover):
    """After the release the object falls onto whatever is under it (within three frames)."""
    rel = np.flatnonzero(s >= tm.s_done)
    if not len(rel):
        return
    t0 = rel[0]
    T_end = mo.settle(world, poses[:, -1], mover)
    T_start = poses[mover, t0].copy()
    for j, t in enumerate(range(t0, len(s))):
        a = min(1.0, (j + 1) / 3.0) ** 2
        T = T_end.copy()
        T[2, 3] = (1 - a) * T_start[2, 3] + a * T_end[2, 3]
        if a < 1.0:
            T[:3, :3] = T_start[:3, :3]
        poses[mover, t] = T


def _hammer_push(world, poses, prm, no_push: bool):
    h, bk = world.index("hammer"), world.index("block")
    size = world.obj("block").parts[0].size
    hp = mo.head_points(world)
    total = 0.0
    for t in range(1, poses.shape[1]):
        poses[bk, t] = poses[bk, t - 1]
        if no_push:
            continue
        prev, now = geo.apply(poses[h, t - 1], hp), geo.apply(poses[h, t], hp)
        poses[bk, t], push = mo.push_block(poses[bk, t], size, prev, now)
        total += push
    prm["block_displacement"] = float(np.linalg.norm(poses[bk, -1, :2, 3] - poses[bk, 0, :2, 3]))


def script_rollout(world: WorldSpec, T: int, label: str, rng: np.random.Generator) -> Motion:
    """The per-frame ground truth of one rollout with the given defect label ("clean" or a defect)."""
    if label not in LABELS:
        raise ValueError(f"unknown rollout label {label!r}; expected one of {', '.join(LABELS)}")
    s = np.linspace(0.0, 1.0, T)
    tm = pr.timing(rng)
    prm: dict[str, Any] = {}
    poses, ee, w = _TASKS[world.task](world, s, tm, rng, label, prm)
    M = len(world.objects)
    deform = np.repeat(np.repeat(np.eye(3)[None, None], M, axis=0), T, axis=1)
    visible = np.ones((M, T), dtype=bool)
    mover = world.index(prm["moved_object"]) if "moved_object" in prm else world.index(world.grasp_object)
    if label == "teleport":
        _teleport(world, s, tm, rng, poses, ee, prm, mover)
    if world.task == "hammer":
        _hammer_push(world, poses, prm, no_push=(label == "interpenetration"))
    if releases(world.task) and label != "interpenetration":
        _drop_after_release(world, s, tm, poses, mover)
    if label == "deformation":
        a, b = rng.uniform(0.4, 0.6), rng.uniform(0.3, 0.5)
        shear = (1 if rng.uniform() < 0.5 else -1) * rng.uniform(0.15, 0.3)
        D = np.diag([a, a, b])
        D[0, 2] = shear
        r = mo.smooth((s - tm.s_carry) / (tm.s_release - tm.s_carry))
        deform[mover] = np.eye(3)[None] + r[:, None, None] * D[None]
        prm.update({"object": world.objects[mover].name, "scale_xy": float(a), "scale_z": float(b), "shear_xz": float(shear)})
    if label == "disappearance":
        ref = world.index(world.reference_object)
        k = int(np.clip(np.searchsorted(s, rng.uniform(tm.s_carry + 0.1, tm.s_release - 0.2)), 1, T - 1))
        visible[ref, k:] = False
        prm.update({"object": world.reference_object, "frame": k})
    prm.setdefault("t_grasp", int(np.searchsorted(s, tm.s_grasp)))
    amp, freq, ph = rng.uniform(0.005, 0.02), rng.uniform(0.5, 2.0), rng.uniform(0, 2 * np.pi)
    gain = 1.0 + amp * (np.sin(2 * np.pi * freq * s + ph) - np.sin(ph))
    return Motion(poses=poses, deform=deform, visible=visible, ee=ee, width=w, gain=gain, params=prm)
