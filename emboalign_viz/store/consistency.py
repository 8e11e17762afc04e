"""Checks across the fields of one decoded value: arrays whose shapes must agree with each other.

The codec checks each field against its annotation; a hand-edited or corrupted session can still hold
fields that disagree (a depth map of another size than the RGB image, masks of a third). Such a value
is refused on load (`emboalign_viz.store.codec.Decoder`), so that the app never opens it as done and
`session validate` names it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

import pipeline.core.types as _types


def checked_npy(arr: np.ndarray, node: dict[str, Any], json_file: str) -> np.ndarray:
    """A side-file array, checked against the dtype and shape its node records (written from issue 13 on).

    Raises:
        ValueError: the file holds an array of another dtype or shape than ``json_file`` says.
    """
    want_dtype, want_shape = node.get("dtype", arr.dtype.str), node.get("shape", list(arr.shape))
    if (want_dtype, want_shape) != (arr.dtype.str, list(arr.shape)):
        raise ValueError(f"dtype {arr.dtype.str} shape {list(arr.shape)}; expected dtype {want_dtype} "
                         f"shape {want_shape}, as {Path(json_file).name} says")
    return arr


def _shape(a: Any) -> tuple[int, ...] | None:
    return tuple(a.shape) if isinstance(a, np.ndarray) else None


def observation_problems(obs: _types.Observation) -> list[tuple[str, str]]:
    """(field, message) for each array of an Observation that disagrees with its RGB image."""
    rgb = _shape(obs.rgb)
    if rgb is None or len(rgb) != 3 or rgb[2] != 3:
        return [("rgb", f"expected an (H, W, 3) image, got shape {rgb}")]
    hw = rgb[:2]
    out = []
    depth = _shape(obs.depth)
    if depth != hw:
        out.append(("depth", f"shape {depth}; expected {hw}, the size of the RGB image {rgb}"))
    elif obs.depth.dtype.kind != "f":
        out.append(("depth", f"dtype {obs.depth.dtype}; expected float metres"))
    masks = _shape(obs.instance_masks)
    if masks != hw:
        out.append(("instance_masks", f"shape {masks}; expected {hw}, the size of the RGB image {rgb}"))
    cam = obs.camera
    if isinstance(cam, _types.Camera) and (cam.height, cam.width) != hw:
        out.append(("camera", f"camera is {cam.width}x{cam.height} px; expected {hw[1]}x{hw[0]}, "
                              f"the size of the RGB image"))
    return out


def keypoints_problems(kps: _types.Keypoints) -> list[tuple[str, str]]:
    """(field, message) for each array of a Keypoints value whose length disagrees with uv's (K, 2)."""
    uv = _shape(kps.uv)
    if uv is None or len(uv) != 2 or uv[1] != 2:
        return [("uv", f"expected (K, 2), got shape {uv}")]
    k = uv[0]
    out = []
    if _shape(kps.xyz) != (k, 3):
        out.append(("xyz", f"shape {_shape(kps.xyz)}; expected ({k}, 3), one row per keypoint of uv"))
    if _shape(kps.instance_ids) != (k,):
        out.append(("instance_ids", f"shape {_shape(kps.instance_ids)}; expected ({k},), one per keypoint"))
    return out


CHECKS: dict[str, Callable[[Any], list[tuple[str, str]]]] = {
    "Observation": observation_problems,
    "Keypoints": keypoints_problems,
}


def value_problems(value: Any) -> list[tuple[str, str]]:
    """(field, message) for each disagreement between the fields of ``value`` (none for unchecked types)."""
    check = CHECKS.get(type(value).__name__)
    return check(value) if check is not None else []
