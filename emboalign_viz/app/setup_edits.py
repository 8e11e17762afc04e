"""The scene setup's edits as pure functions: masks on an `Observation`, and programs to start from.

`emboalign_viz.app.setup_actions` applies them on the app's worker; tests call them directly.

- A mask drawn (or drawn again) takes only pixels that no other object's mask holds; ids stay 1..n
  (0 is the background) after every add or delete, in the order the objects were added.
- The observation's backend says which segmenter made its masks: "<import backend>+masks:<segmenter>".
- `template_program` lists the keypoints and their objects in comments and names the grasp keypoint.
"""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np

from pipeline.core.types import Observation

MASKS_TAG = "+masks:"  # the observation's backend after setup: "<import backend>+masks:<segmenter>"
NAME_RE = re.compile(r"[A-Za-z0-9_\-]{1,40}")
GRASP_LINE = re.compile(r"^grasp_keypoint\s*=.*$", re.MULTILINE)


def check_name(name: str, obs: Observation, except_id: int | None = None) -> str:
    """The object name cleaned (spaces become _), or ValueError saying what is wrong."""
    n = re.sub(r"\s+", "_", str(name).strip())
    if not NAME_RE.fullmatch(n):
        raise ValueError(f"object name {name!r}: use 1-40 letters, digits, _ or - (e.g. red_block)")
    if any(v == n and k != except_id for k, v in obs.instance_names.items()):
        raise ValueError(f"object name {n!r} is taken: every mask needs its own name")
    return n


def _renumbered(obs: Observation, ids: np.ndarray, names: dict[int, str], backend: str | None = None) -> Observation:
    """The observation with instance ids 1..n in the order of the old ids (0 stays background)."""
    new_ids = np.zeros_like(ids, dtype=np.int32)
    new_names = {}
    for n, old in enumerate(sorted(names), start=1):
        new_ids[ids == old] = n
        new_names[n] = names[old]
    return replace(obs, instance_masks=new_ids, instance_names=new_names, backend=backend or obs.backend)


def masks_backend(obs: Observation, segmenter: str) -> str:
    """The observation's backend once `segmenter` made (some of) its masks."""
    return obs.backend.split(MASKS_TAG)[0] + MASKS_TAG + segmenter


def put_mask(obs: Observation, mask: np.ndarray, name: str, segmenter: str, replace_id: int | None = None
             ) -> Observation:
    """A new mask (or mask `replace_id` drawn again): it takes only pixels no other object holds."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != obs.instance_masks.shape:
        raise ValueError(f"mask shape {mask.shape} != image {obs.instance_masks.shape}")
    ids = np.asarray(obs.instance_masks, dtype=np.int32).copy()
    names = dict(obs.instance_names)
    if replace_id is not None:
        if replace_id not in names:
            raise ValueError(f"no mask {replace_id} to segment again (masks: {sorted(names) or 'none'})")
        ids[ids == replace_id] = 0
    free = mask & (ids == 0)
    if not free.any():
        raise ValueError(f"{segmenter} found no pixel for {name!r} outside the other objects' masks: draw the "
                         "box tighter, click a point on the object, or delete the mask that covers it")
    iid = replace_id if replace_id is not None else max(names, default=0) + 1
    ids[free] = iid
    names[iid] = name
    return _renumbered(obs, ids, names, masks_backend(obs, segmenter))


def delete_mask(obs: Observation, iid: int) -> Observation:
    """The observation without mask `iid` (its pixels become background; ids renumbered 1..n)."""
    if iid not in obs.instance_names:
        raise ValueError(f"no mask {iid} (masks: {sorted(obs.instance_names) or 'none'})")
    ids = np.where(obs.instance_masks == iid, 0, obs.instance_masks).astype(np.int32)
    names = {k: v for k, v in obs.instance_names.items() if k != iid}
    return _renumbered(obs, ids, names)


def rename_mask(obs: Observation, iid: int, name: str) -> Observation:
    """The observation with mask `iid` named `name` (checked by `check_name`)."""
    if iid not in obs.instance_names:
        raise ValueError(f"no mask {iid} (masks: {sorted(obs.instance_names) or 'none'})")
    return replace(obs, instance_names={**obs.instance_names, iid: check_name(name, obs, except_id=iid)})


# ---- programs ---------------------------------------------------------------------------------------


def template_program(obs: Observation, kp, grasp: int = 0) -> str:
    """A program to start from: the keypoints and their objects in comments, three constraints over
    the grasp keypoint and a keypoint of another object, and a `grasp_keypoint = i` line."""
    if kp is None or kp.count == 0:
        raise ValueError("no keypoints yet: propose them from the masks first")
    g = int(grasp) if 0 <= int(grasp) < kp.count else 0
    other = next((k for k in range(kp.count) if kp.object_names[k] != kp.object_names[g]), g)
    framed = np.allclose(np.asarray(obs.camera.T_world_cam), np.eye(4))
    up = ("[0.0, -0.05, 0.0])  # camera-framed scene: -y of the camera is roughly up"
          if framed else "[0.0, 0.0, 0.05])  # world +z is up")
    lines = [f"# Task: {obs.instruction}", "# Keypoints (index: object, kind, pixel u, v):"]
    lines += [f"#   {k}: {kp.object_names[k]} ({kp.kinds[k]}) at {kp.uv[k, 0]:.0f}, {kp.uv[k, 1]:.0f}"
              for k in range(kp.count)]
    lines += ["# A constraint is def name(end_effector, keypoints) -> float, <= 0 when satisfied; its docstring",
              "# is what the page shows. Stage 1 ends at the grasp, stage 2 carries the grasped object.",
              "", "",
              "def stage1_subgoal_constraint1(end_effector, keypoints):",
              f'    """The gripper reaches keypoint {g} ({kp.object_names[g]})."""',
              f"    return np.linalg.norm(end_effector - keypoints[{g}]) - 0.01", "", "",
              "def stage2_subgoal_constraint1(end_effector, keypoints):",
              f'    """Keypoint {g} ends 5 cm above keypoint {other} ({kp.object_names[other]}); edit to the task."""',
              f"    offset = np.array({up}",
              f"    return np.linalg.norm(keypoints[{g}] - (keypoints[{other}] + offset)) - 0.02", "", "",
              "def stage2_path_constraint1(end_effector, keypoints):",
              f'    """The {kp.object_names[g]} stays in the gripper."""',
              f"    return get_grasping_cost_by_keypoint_idx({g})", "", "",
              "num_stages = 2", f"grasp_keypoints = [{g}, -1]", f"release_keypoints = [-1, {g}]",
              f"grasp_keypoint = {g}", ""]
    return "\n".join(lines)


def with_grasp_keypoint(source: str, index: int) -> str:
    """The source with its `grasp_keypoint = ...` line set to `index` (appended when it has none)."""
    line = f"grasp_keypoint = {int(index)}"
    if GRASP_LINE.search(source):
        return GRASP_LINE.sub(line, source, count=1)
    return source.rstrip("\n") + "\n\n" + line + "\n"
