"""The calibration folder's poses file: which image was taken at which flange pose.

`poses.json` (format "emboalign-calibration-poses/1"):

```json
{"format": "emboalign-calibration-poses/1",
 "pose_frame": "flange",
 "views": [
   {"image": "view_000.png", "pose": [x, y, z, rx, ry, rz]},
   {"image": "view_001.png", "T_base_flange": [[r, r, r, x], [r, r, r, y], [r, r, r, z], [0, 0, 0, 1]]},
   {"image": "view_002.png", "pose": [...], "q_deg": [j1, j2, j3, j4, j5, j6]}
 ]}
```

- `pose` is the controller's GetPose: x, y, z mm and rx, ry, rz deg (R = Rz @ Ry @ Rx), the flange
  (or the active tool's TCP) in the robot base. `T_base_flange` is the same pose as a 4x4 in metres.
  Give one of the two per view. `q_deg` (the joints, degrees) is kept for the record only.
- `image` is relative to the images folder. A bare list of views is read as well.
- `pose_frame` says what the pose is of: "flange" (tool 0, the default) or "tcp". Whatever rigid
  frame it is, the result is relative to that frame (the board, or the camera, rides on it).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.robot.frames import T_to_dobot_pose, dobot_pose_to_T
from pipeline.robot.setup import RobotSetupError, check_rigid

POSES_FORMAT = "emboalign-calibration-poses/1"
POSES_FILE = "poses.json"


@dataclass(frozen=True, eq=False)
class PoseEntry:
    """One view: the image's file name, T_base_flange (4, 4) m, and the joints (deg) when recorded."""

    image: str
    T_base_flange: np.ndarray
    q_deg: tuple[float, ...] | None = None


def read_poses(path: str | Path) -> tuple[list[PoseEntry], str]:
    """The views of a poses file and its `pose_frame`; errors name the file, the view and the field."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise RobotSetupError(where, "file", "no such poses file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RobotSetupError(where, "file", f"not valid JSON ({e.msg} at line {e.lineno})") from None
    frame = "flange"
    if isinstance(data, dict):
        if "views" not in data:
            raise RobotSetupError(where, "views", f"expected a list of views; got keys {sorted(data)}")
        fmt = data.get("format", POSES_FORMAT)
        if fmt != POSES_FORMAT:
            raise RobotSetupError(where, "format", f"expected {POSES_FORMAT!r}, got {fmt!r}")
        frame = str(data.get("pose_frame", "flange"))
        if frame not in ("flange", "tcp"):
            raise RobotSetupError(where, "pose_frame", f"expected \"flange\" or \"tcp\", got {frame!r}")
        data = data["views"]
    if not isinstance(data, list) or not data:
        raise RobotSetupError(where, "views", "expected a non-empty list of views")
    out = []
    for i, v in enumerate(data):
        f = f"views[{i}]"
        if not isinstance(v, dict) or not isinstance(v.get("image"), str):
            raise RobotSetupError(where, f"{f}.image", "expected an object with an image file name")
        has = [k for k in ("pose", "T_base_flange") if k in v]
        if len(has) != 1:
            raise RobotSetupError(where, f, "expected exactly one of pose (x, y, z mm, rx, ry, rz deg) or "
                                            f"T_base_flange (4x4, m); got {has or 'neither'}")
        try:
            vals = np.asarray(v[has[0]], dtype=np.float64)
        except (TypeError, ValueError):
            raise RobotSetupError(where, f"{f}.{has[0]}", "expected numbers") from None
        if has[0] == "pose":
            if vals.shape != (6,) or not np.all(np.isfinite(vals)):
                raise RobotSetupError(where, f"{f}.pose", f"expected 6 finite numbers (mm, deg), got {v['pose']!r}")
            T = dobot_pose_to_T(vals)
        else:
            if vals.shape != (4, 4):
                raise RobotSetupError(where, f"{f}.T_base_flange", f"expected a 4x4 matrix, got shape {vals.shape}")
            T = check_rigid(vals, where, f"{f}.T_base_flange", max_m=5.0)
        if abs(T[:3, 3]).max() > 5.0:
            raise RobotSetupError(where, f"{f}.{has[0]}", "the flange is more than 5 m from the base (pose is mm, "
                                                          "T_base_flange metres)")
        q = v.get("q_deg")
        out.append(PoseEntry(v["image"], T, None if q is None else tuple(float(x) for x in q)))
    return out, frame


def _write_json_atomic(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def append_view(folder: str | Path, pose_mm_deg, *, image: str | None = None, q_deg=None) -> dict:
    """Add one captured view to `folder`/poses.json (made when missing); returns the stored entry.

    Without `image` the entry names the image the camera should save next to it ("view_NNN.png").
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / POSES_FILE
    data = {"format": POSES_FORMAT, "pose_frame": "flange", "views": []}
    if path.is_file():
        read_poses(path)  # refuse to extend a broken file
        data = json.loads(path.read_text())
        if isinstance(data, list):
            data = {"format": POSES_FORMAT, "pose_frame": "flange", "views": data}
    pose = np.asarray(pose_mm_deg, dtype=np.float64).reshape(6)
    entry = {"image": image or f"view_{len(data['views']):03d}.png", "pose": [round(float(x), 6) for x in pose]}
    if q_deg is not None:
        entry["q_deg"] = [round(float(x), 6) for x in np.asarray(q_deg, dtype=np.float64).reshape(6)]
    data["views"].append(entry)
    _write_json_atomic(path, data)
    return entry


def write_poses(folder: str | Path, names: list[str], T_base_flange: np.ndarray) -> Path:
    """Write a whole poses.json with GetPose-style poses (mm, deg) for the given images."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    views = [{"image": n, "pose": [round(float(x), 6) for x in T_to_dobot_pose(T)]} for n, T in zip(names, T_base_flange)]
    path = folder / POSES_FILE
    _write_json_atomic(path, {"format": POSES_FORMAT, "pose_frame": "flange", "views": views})
    return path
