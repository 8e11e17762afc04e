"""Edits of the keypoints the VLM saw: move, add, delete, renumber (pure functions).

Each edit takes the observation and the current `Keypoints` and returns a new `Keypoints` (the caller
stores it as a new version with `Trial.set_keypoints`). A moved or added keypoint is lifted again from
the observation depth (the median valid depth of its object's mask in a small window around the
pixel, as the proposal does) and takes the instance id of the mask under the pixel; every other
keypoint keeps its position. The annotated image and the crowded label pairs are always redrawn, so
the image matches the new numbering.

Indices are what the constraint program refers to: an added keypoint gets the next free index, so
existing indices keep their meaning; deleting or renumbering shifts them (the constraints stage goes
stale and the embedded VLM writes its program again from the new numbering).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np

from pipeline.core.types import Keypoints, Observation
from pipeline.depth.lifting import backproject
from pipeline.keypoints.proposal import annotate_keypoints, robust_depth

EDIT_BACKEND = "user-edit"
DEPTH_WINDOW = 5  # side of the window whose median valid mask depth lifts an edited keypoint


class KeypointEditError(ValueError):
    """An edit that cannot be made (a pixel off every object mask, an index out of range, ...)."""


def depth_on_mask(obs: Observation, u: float, v: float, instance_id: int, window: int = DEPTH_WINDOW) -> float:
    """Median valid depth (m) of mask `instance_id` in a window around (u, v), widened up to 4x; nan if none."""
    return robust_depth(np.asarray(obs.depth), np.asarray(obs.instance_masks) == int(instance_id), u, v, window)


def instance_at(obs: Observation, u: float, v: float) -> int:
    """The instance id of the mask under pixel (u, v); 0 is the background / table."""
    H, W = np.asarray(obs.instance_masks).shape
    ui, vi = int(round(u)), int(round(v))
    if not (0 <= ui < W and 0 <= vi < H):
        raise KeypointEditError(f"pixel (u={u:g}, v={v:g}) is outside the {W}x{H} image")
    return int(np.asarray(obs.instance_masks)[vi, ui])


def lift_pixel(obs: Observation, u: float, v: float) -> tuple[np.ndarray, int, str]:
    """(xyz (3,), instance id, object name) of a keypoint placed at (u, v) on an object mask.

    Raises:
        KeypointEditError: the pixel is outside the image, on the background, or has no valid depth.
    """
    iid = instance_at(obs, u, v)
    if iid == 0:
        raise KeypointEditError(f"pixel (u={u:g}, v={v:g}) is not on an object mask (it is background); "
                                "place keypoints on an object")
    z = depth_on_mask(obs, u, v, iid)
    if not np.isfinite(z):
        raise KeypointEditError(f"pixel (u={u:g}, v={v:g}): no valid depth on its object's mask nearby")
    xyz = backproject(np.array([[u, v]], dtype=np.float64), np.array([z]), obs.camera)[0]
    return xyz, iid, obs.instance_names.get(iid, f"object_{iid}")


def rebuild(obs: Observation, kp: Keypoints, *, uv: np.ndarray, xyz: np.ndarray, instance_ids: Sequence[int],
            object_names: Sequence[str], kinds: Sequence[str]) -> Keypoints:
    """A Keypoints with these rows, the annotated image redrawn and the crowded pairs recomputed."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = uv.shape[0]
    if not (xyz.shape[0] == len(instance_ids) == len(object_names) == len(kinds) == n):
        raise ValueError("rebuild: uv, xyz, instance_ids, object_names and kinds should have one row per keypoint.")
    annotated, crowded = annotate_keypoints(obs.rgb, uv)
    return replace(kp, uv=uv, xyz=xyz, instance_ids=np.asarray(instance_ids, dtype=np.int32).reshape(n),
                   object_names=tuple(object_names), kinds=tuple(kinds), annotated_rgb=annotated,
                   crowded=crowded, backend=EDIT_BACKEND)


def _rows(kp: Keypoints) -> tuple[np.ndarray, np.ndarray, list[int], list[str], list[str]]:
    return (np.array(kp.uv, dtype=np.float64).reshape(-1, 2), np.array(kp.xyz, dtype=np.float64).reshape(-1, 3),
            [int(i) for i in kp.instance_ids], list(kp.object_names), list(kp.kinds))


def _check_index(kp: Keypoints, i: int, name: str = "index") -> int:
    if isinstance(i, bool) or int(i) != i or not 0 <= int(i) < kp.count:
        raise KeypointEditError(f"{name}: expected a keypoint index 0..{kp.count - 1}, got {i!r}")
    return int(i)


def move_keypoint(obs: Observation, kp: Keypoints, index: int, u: float, v: float) -> Keypoints:
    """Keypoint `index` moved to pixel (u, v) and lifted again; it takes the object under the pixel."""
    i = _check_index(kp, index)
    xyz_new, iid, name = lift_pixel(obs, u, v)
    uv, xyz, ids, names, kinds = _rows(kp)
    uv[i] = (u, v)
    xyz[i] = xyz_new
    ids[i], names[i], kinds[i] = iid, name, "user"
    return rebuild(obs, kp, uv=uv, xyz=xyz, instance_ids=ids, object_names=names, kinds=kinds)


def add_keypoint(obs: Observation, kp: Keypoints, u: float, v: float) -> Keypoints:
    """A new keypoint at pixel (u, v) on an object mask, numbered after the existing ones."""
    xyz_new, iid, name = lift_pixel(obs, u, v)
    uv, xyz, ids, names, kinds = _rows(kp)
    return rebuild(obs, kp, uv=np.vstack([uv, [[u, v]]]), xyz=np.vstack([xyz, xyz_new[None]]),
                   instance_ids=ids + [iid], object_names=names + [name], kinds=kinds + ["user"])


def reorder_keypoints(obs: Observation, kp: Keypoints, order: Sequence[int]) -> Keypoints:
    """Renumber: new keypoint j is old keypoint order[j] (`order` is a permutation of 0..K-1)."""
    order = [int(o) for o in order]
    if sorted(order) != list(range(kp.count)):
        raise KeypointEditError(f"order: expected a permutation of 0..{kp.count - 1} (each index once), got {order}")
    uv, xyz, ids, names, kinds = _rows(kp)
    return rebuild(obs, kp, uv=uv[order], xyz=xyz[order], instance_ids=[ids[o] for o in order],
                   object_names=[names[o] for o in order], kinds=[kinds[o] for o in order])


def delete_keypoint(obs: Observation, kp: Keypoints, index: int) -> Keypoints:
    """Keypoint `index` removed; the ones after it move down by one."""
    i = _check_index(kp, index)
    keep = [k for k in range(kp.count) if k != i]
    uv, xyz, ids, names, kinds = _rows(kp)
    return rebuild(obs, kp, uv=uv[keep], xyz=xyz[keep], instance_ids=[ids[k] for k in keep],
                   object_names=[names[k] for k in keep], kinds=[kinds[k] for k in keep])


def swap_keypoints(obs: Observation, kp: Keypoints, i: int, j: int) -> Keypoints:
    """Keypoints i and j exchange their numbers."""
    i, j = _check_index(kp, i, "index"), _check_index(kp, j, "swap with")
    order = list(range(kp.count))
    order[i], order[j] = order[j], order[i]
    return reorder_keypoints(obs, kp, order)


def renumber_left_to_right(obs: Observation, kp: Keypoints) -> Keypoints:
    """Numbered by u, then v (the proposal's convention, as in ReKep)."""
    order = sorted(range(kp.count), key=lambda k: (float(kp.uv[k, 0]), float(kp.uv[k, 1])))
    return reorder_keypoints(obs, kp, order)


def parse_order(text: str, count: int) -> list[int]:
    """A renumbering typed as "2, 0, 1, 3" (the old index of each new position)."""
    try:
        order = [int(p) for p in text.replace(",", " ").split()]
    except ValueError:
        raise KeypointEditError(f"order: expected whole numbers separated by commas, got {text!r}") from None
    if sorted(order) != list(range(count)):
        raise KeypointEditError(f"order: expected each of 0..{count - 1} exactly once, got {order}")
    return order
