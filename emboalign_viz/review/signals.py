"""The measurements triage reasons from, each from stored stage outputs only.

- `object_motion`: per object of a lifted rollout, its keypoints' centroid path, its largest one-frame
  jump, how far its keypoints' pairwise distances drift (a rigid body keeps them), how many of its
  keypoints vanished.
- `moving_object`: which object a rollout moves.
- `program_refs`: which keypoints each constraint reads (from the program's AST), which objects its
  docstring names, and where the two disagree.
- `grasped_surface`, `grasp_hold`, `contact_distance`: the grasped object's observed points, what the
  fingers close on of them, and whether a contact touches them.
- `image_still_depth_moving`: objects still in the image whose lifted depth changes over time.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass

import numpy as np

from pipeline.core.types import ConstraintProgram, Grasp, Keypoints, Observation, Track2D, Track3D
from pipeline.depth.completion import VANISHED
from pipeline.grasp.base import object_points


@dataclass(frozen=True)
class ObjectMotion:
    """One object's keypoints through one lifted rollout."""

    instance: int
    name: str
    keypoints: tuple[int, ...]
    travel: float  # largest distance of the centroid from where it started (m)
    jump: float  # largest one-frame centroid step (m)
    jump_t: int  # the step is from jump_t - 1 to jump_t
    typical_step: float  # median one-frame step over the frames where it moves (m)
    drift: float  # largest RMS change of its keypoints' pairwise distances from frame 0 (m)
    drift_ts: tuple[int, ...]  # timesteps where the drift is over half its largest value
    vanished: int  # frames where at least half of its keypoints vanished


def _centroid(xyz: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(xyz).all(-1)
        w = finite[..., None].astype(float)
        s = np.where(finite[..., None], xyz, 0.0).sum(1)
        n = np.maximum(w.sum(1), 1e-12)
        c = s / n
    c[~finite.any(1)] = np.nan
    return c


def object_motion(track: Track3D, keypoints: Keypoints) -> list[ObjectMotion]:
    """`ObjectMotion` of every object with keypoints, for one lifted rollout."""
    xyz = np.asarray(track.xyz, dtype=np.float64)
    ids = np.asarray(keypoints.instance_ids)
    fill = None if track.fill is None else np.asarray(track.fill)
    out = []
    for inst in sorted(set(ids.tolist())):
        ks = np.flatnonzero(ids == inst)
        p = xyz[:, ks]
        c = _centroid(p)
        ok = np.isfinite(c).all(-1)
        travel = float(np.nanmax(np.linalg.norm(c - c[0], axis=-1))) if ok[0] and ok.any() else 0.0
        steps = np.linalg.norm(np.diff(c, axis=0), axis=-1)
        steps = np.where(np.isfinite(steps), steps, 0.0)
        jt = int(np.argmax(steps)) + 1 if steps.size else 0
        moving = steps[steps > 1e-3]
        typical = float(np.median(moving)) if moving.size else 0.0
        drift, drift_ts = 0.0, ()
        if ks.size >= 2:
            d = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)  # (T, k, k)
            iu = np.triu_indices(ks.size, 1)
            dd = d[:, iu[0], iu[1]] - d[0, iu[0], iu[1]]
            with np.errstate(invalid="ignore"):
                rms = np.sqrt(np.nanmean(dd * dd, axis=1))
            rms = np.where(np.isfinite(rms), rms, 0.0)
            drift = float(rms.max())
            drift_ts = tuple(int(t) for t in np.flatnonzero(rms > 0.5 * drift)) if drift > 0 else ()
        vanished = int(((fill[:, ks] == VANISHED).mean(1) >= 0.5).sum()) if fill is not None else 0
        name = keypoints.object_names[int(ks[0])]
        out.append(ObjectMotion(int(inst), name, tuple(int(k) for k in ks), travel, float(steps.max(initial=0.0)),
                                jt, typical, drift, drift_ts, vanished))
    return out


def moving_object(motions: list[ObjectMotion]) -> ObjectMotion | None:
    """The object that travels furthest (None when there is none)."""
    return max(motions, key=lambda m: m.travel) if motions else None


@dataclass(frozen=True)
class ConstraintRefs:
    """What one constraint reads, what its docstring names, and where they disagree."""

    constraint: str
    reads: tuple[int, ...]  # keypoint indices the code reads
    read_objects: tuple[str, ...]
    named_objects: tuple[str, ...]  # objects its docstring names
    named_keypoints: tuple[int, ...]  # keypoint numbers its docstring names
    unnamed_reads: tuple[int, ...]  # read keypoints on an object the docstring does not name
    background_reads: tuple[int, ...]  # read keypoints on no object (instance 0: table / background)
    odd_in_group: tuple[tuple[int, tuple[int, ...]], ...] = ()  # (k, the group) where k is the only keypoint of
    # its object among the keypoints one aggregate (a min/max/mean chain, a sum) combines


_AGGREGATES = {"minimum", "maximum", "mean", "median", "stack", "array", "vstack", "sum", "average"}


def _is_aggregate(node: ast.AST) -> bool:
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        return True
    if isinstance(node, ast.Call):
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
        return name in _AGGREGATES
    return isinstance(node, (ast.List, ast.Tuple))


def _direct_reads(node: ast.AST) -> list[int]:
    return [int(n.slice.value) for n in ast.walk(node)
            if isinstance(n, ast.Subscript) and isinstance(n.value, ast.Name) and n.value.id == "keypoints"
            and isinstance(n.slice, ast.Constant) and type(n.slice.value) is int]


def _groups(fn: ast.FunctionDef) -> list[tuple[int, ...]]:
    """The keypoints each outermost aggregate of `fn` combines (an aggregate inside another is part of it)."""
    out, inner = [], set()
    for node in ast.walk(fn):
        if id(node) in inner or not _is_aggregate(node):
            continue
        for sub in ast.walk(node):
            if sub is not node and _is_aggregate(sub):
                inner.add(id(sub))
        ks = tuple(sorted(set(_direct_reads(node))))
        if len(ks) >= 3:
            out.append(ks)
    return out


def _odd_ones(groups: list[tuple[int, ...]], ids: np.ndarray) -> list[tuple[int, tuple[int, ...]]]:
    out = []
    for ks in groups:
        objs = [int(ids[k]) for k in ks if 0 <= k < ids.size]
        for k in ks:
            if 0 <= k < ids.size and objs.count(int(ids[k])) == 1 and len(objs) - 1 >= 2 \
                    and len(set(objs)) == 2:
                out.append((int(k), ks))
    return out


def _int_reads(fn: ast.FunctionDef, helpers: dict[str, ast.FunctionDef], depth: int = 0) -> set[int]:
    """Integer keypoint indices a constraint reads: `keypoints[i]`, and int arguments of helper calls that
    pass `keypoints` on (followed one level into the helper's own `keypoints[...]` by position)."""
    out: set[int] = set()
    for node in ast.walk(fn):
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) and node.value.id == "keypoints":
            sl = node.slice
            if isinstance(sl, ast.Constant) and isinstance(sl.value, int):
                out.add(int(sl.value))
            elif isinstance(sl, ast.Tuple) and sl.elts and isinstance(sl.elts[0], ast.Constant) \
                    and isinstance(sl.elts[0].value, int):
                out.add(int(sl.elts[0].value))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in helpers and depth < 2:
            passes = any(isinstance(a, ast.Name) and a.id == "keypoints" for a in node.args)
            if passes:
                out |= {int(a.value) for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, int)
                        and not isinstance(a.value, bool)}
    return out


_KP_WORDS = re.compile(r"keypoints?\s+((?:\d+)(?:\s*(?:,|and|to|or)\s*\d+)*)", re.I)


def _named(doc: str, names: dict[int, str]) -> tuple[set[int], set[int]]:
    """(instances the docstring names, keypoint numbers it names)."""
    text = doc.lower()
    words = set(re.findall(r"[a-z]+", text))
    tokens = {i: set(n.lower().split("_")) for i, n in names.items()}
    named = set()
    for i, toks in tokens.items():
        shared = set().union(*(t for j, t in tokens.items() if j != i)) if len(tokens) > 1 else set()
        own = toks - shared
        if (own and own <= words) or " ".join(sorted(toks)) in " ".join(sorted(words)) or \
                names[i].lower().replace("_", " ") in text:
            named.add(i)
    nums = set()
    for m in _KP_WORDS.finditer(doc):
        nums |= {int(x) for x in re.findall(r"\d+", m.group(1))}
    return named, nums


def program_refs(program: ConstraintProgram, keypoints: Keypoints, instance_names: dict[int, str]) -> list[ConstraintRefs]:
    """`ConstraintRefs` of every enabled constraint that compiled ([] when the source does not parse)."""
    try:
        tree = ast.parse(program.source)
    except SyntaxError:
        return []
    fns = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}
    specs = {c.name: c for c in program.constraints}
    helpers = {k: v for k, v in fns.items() if k not in specs}
    ids = np.asarray(keypoints.instance_ids)
    K = ids.size
    out = []
    for name, spec in specs.items():
        if spec.error or not spec.enabled or name not in fns:
            continue
        reads = sorted(k for k in _int_reads(fns[name], helpers) if 0 <= k < K)
        named, nums = _named(spec.doc or "", instance_names)
        objs = sorted({keypoints.object_names[k] for k in reads})
        unnamed = tuple(k for k in reads if named and int(ids[k]) not in named and k not in nums)
        background = tuple(k for k in reads if int(ids[k]) == 0)
        odd = tuple(_odd_ones(_groups(fns[name]), ids))
        out.append(ConstraintRefs(name, tuple(reads), tuple(objs),
                                  tuple(sorted(instance_names[i] for i in named)), tuple(sorted(nums)),
                                  unnamed, background, odd))
    return out


def grasped_surface(grasp: Grasp, observation: Observation) -> np.ndarray:
    """(P, 3) world points of the grasped object as the observation saw it (empty when no mask has its name)."""
    inst = next((i for i, n in observation.instance_names.items() if n == grasp.object_name), None)
    return object_points(observation, inst) if inst is not None else np.zeros((0, 3))


def grasp_hold(grasp: Grasp, pts: np.ndarray, slab_half_width: float = 0.011, reach: float = 0.052,
               tip: float = 0.006) -> tuple[float, float, float, int]:
    """Where the closing fingers meet the grasped object: (off-centre, lo, hi, points).

    The fingers sweep a slab in the grasp frame (x the closing axis, z the approach): |y| <=
    slab_half_width and -reach <= z <= tip (the embedded gripper's, `pipeline.grasp.embedded.AntipodalConfig`).
    The object's observed points in that slab span [lo, hi] along x (metres, 0 = the grasp centre); the
    fingers close on that span, so its middle should be the grasp centre: off-centre = |lo + hi| / 2
    (inf when no observed point is in the slab). `pts`: `grasped_surface`.
    """
    if pts.shape[0] == 0:
        return float("inf"), float("nan"), float("nan"), 0
    T = np.asarray(grasp.T_world_grasp, dtype=np.float64)
    rel = (pts - T[:3, 3]) @ T[:3, :3]
    inside = (np.abs(rel[:, 1]) <= slab_half_width) & (rel[:, 2] >= -reach) & (rel[:, 2] <= tip)
    if not inside.any():
        return float("inf"), float("nan"), float("nan"), 0
    lo, hi = float(rel[inside, 0].min()), float(rel[inside, 0].max())
    return abs(lo + hi) / 2.0, lo, hi, int(inside.sum())


def contact_distance(grasp: Grasp, pts: np.ndarray) -> float:
    """Distance from the nearer of the grasp's contacts to its object's nearest observed point `pts`
    (`grasped_surface`; m, inf without points). An antipodal grasp found on the object has a contact on
    what was seen of it."""
    contacts = np.asarray(grasp.contacts, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0 or contacts.shape[0] == 0:
        return float("inf")
    return min(float(np.min(np.linalg.norm(pts - q, axis=1))) for q in contacts)


def image_still_depth_moving(track2d: Track2D, track3d: Track3D, keypoints: Keypoints, still_px: float = 1.5,
                             clear_px: float = 30.0) -> list[tuple[str, float, float, tuple[int, ...]]]:
    """Objects that stay still in the image while their lifted 3D position moves: (name, image motion px,
    3D travel m (the median over its keypoints), timesteps where it is over half its largest) per object.

    A still object whose depth changes means the calibrated depth is not consistent over time. Frames where
    another object's keypoints come within `clear_px` of it in the image are left out: something over it
    (a carried object, a pressed lever) gives its pixels that object's depth, which is occlusion, not a
    depth error."""
    ids = np.asarray(keypoints.instance_ids)
    uv = np.asarray(track2d.uv, dtype=np.float64)
    vis = np.asarray(track2d.visible, dtype=bool)
    xyz = np.asarray(track3d.xyz, dtype=np.float64)
    seen = np.asarray(track3d.fill) == 0 if track3d.fill is not None else np.asarray(track3d.valid, dtype=bool)
    out = []
    for inst in sorted(set(ids.tolist())):
        ks = np.flatnonzero(ids == inst)
        both = vis[:, ks] & seen[:, ks]  # (T, k) seen in the image and lifted from depth
        keep = both.all(0)
        if keep.sum() < 2 or not both[0].all():
            continue
        k = ks[keep]
        img = np.linalg.norm(uv[:, k] - uv[0, k], axis=-1).max(axis=1)  # (T,)
        still = img <= still_px
        if still.sum() < max(3, 0.5 * len(img)):
            continue
        others = np.flatnonzero(ids != inst)
        clear = np.ones(len(img), dtype=bool)
        if others.size:
            gap = np.linalg.norm(uv[:, k, None, :] - uv[:, None, others, :], axis=-1)  # (T, k, o)
            gap = np.where(np.isfinite(gap), gap, np.inf)
            clear = gap.min(axis=(1, 2)) > clear_px
        per = np.linalg.norm(xyz[:, k] - xyz[0, k], axis=-1)  # (T, k): each keypoint's own 3D motion
        d = np.median(per, axis=1)  # one keypoint whose depth pixel is covered does not move the median
        d = np.where(still & clear & np.isfinite(d), d, 0.0)
        travel = float(d.max())
        ts = tuple(int(t) for t in np.flatnonzero(d > 0.5 * travel)) if travel > 0 else ()
        out.append((keypoints.object_names[int(k[0])], float(img[still].max()), travel, ts))
    return out
