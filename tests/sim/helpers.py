"""Test helpers for the embedded tabletop: simple keypoints and constraint evaluation by `exec`."""

from __future__ import annotations

import numpy as np

from pipeline.constraints import parse_program, scope_mask
from pipeline.core.types import Keypoints, Observation
from pipeline.sim._rollouts import SimPrivate
from pipeline.sim._truth import keypoint_tracks
from pipeline.sim._world import WorldSpec


def simple_keypoints(obs: Observation) -> Keypoints:
    """Per object: the mask pixel nearest its centroid and the four mask extrema, lifted with depth."""
    uv, names, ids, kinds = [], [], [], []
    for iid, name in sorted(obs.instance_names.items()):
        vv, uu = np.nonzero(obs.instance_masks == iid)
        if len(uu) == 0:
            continue
        c = np.argmin((uu - uu.mean()) ** 2 + (vv - vv.mean()) ** 2)
        picks = [c, np.argmin(uu), np.argmax(uu), np.argmin(vv), np.argmax(vv)]
        for j, p in enumerate(picks):
            uv.append((float(uu[p]), float(vv[p])))
            names.append(name)
            ids.append(iid)
            kinds.append("interior" if j == 0 else "extremum")
    uv = np.array(uv)
    K, T = obs.camera.K, obs.camera.T_world_cam
    z = obs.depth[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64)
    pc = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    xyz = pc @ T[:3, :3].T + T[:3, 3]
    return Keypoints(uv=uv, xyz=xyz, instance_ids=np.array(ids, dtype=np.int32), object_names=tuple(names),
                     kinds=tuple(kinds), annotated_rgb=obs.rgb, crowded=(), backend="test:simple")


def compile_program(source: str) -> dict[str, object]:
    """Trusted test code only: exec the program and return its constraint functions by name."""
    scope: dict[str, object] = {"np": np}
    exec(compile(source, "<program>", "exec"), scope)
    return {k: v for k, v in scope.items() if k.startswith("stage") and callable(v)}


def program_values(world: WorldSpec, private: SimPrivate, i: int, kp: Keypoints, source: str, meta: dict,
                   depth: np.ndarray | None = None, squared_sum: bool = False) -> dict[str, float]:
    """Worst value of each constraint over its scope (the pipeline's `scope_mask`: a sub-goal at its stage's
    last frame, a path constraint at every frame of its stage); with `squared_sum`, its share of Eq. 2's
    cost instead (the squared hinges summed over the scope)."""
    fns = compile_program(source)
    tracks = keypoint_tracks(world, private, i, kp, depth)
    mask = scope_mask(parse_program(source, metadata=meta), len(tracks))
    names = [c.name for c in parse_program(source, metadata=meta).constraints]
    g = meta["grasp_keypoint"]
    out = {}
    for name, fn in fns.items():
        steps = np.flatnonzero(mask[:, names.index(name)])
        vals = [float(fn(tracks[t, g], tracks[t])) for t in steps]
        out[name] = max(vals) if not squared_sum else float(sum(max(v, 0.0) ** 2 for v in vals))
    return out
