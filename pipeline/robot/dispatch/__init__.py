"""Dispatch of one trial to a Dobot Nova 2 (the simulated controller or the real arm).

`prepare` plans and pre-flights a Trial from the robot's current joints; `Dispatcher.run` sends the
`Prepared` result only when armed and safe, and watches it while streaming; the `DispatchRecord` it
returns is judged by `pipeline.execute.execution_from_dispatch`.

- `limits.py`: `DispatchConfig` (streaming and monitoring limits) and `check_stream`.
- `prepare.py`: `Prepared`, `prepare`, `prepare_poses`, `scene_cloud` (the collision cloud) and
  `dry_run_frames` (the plan animated for the viewer).
- `stream.py`: `Dispatcher`, the guarded ServoJ stream and its monitoring, and `DispatchRecord`.
- `process.py`: `DispatchProcess`, the `Dispatcher` run in a dedicated (real-time where permitted)
  process that owns the controller link; the app and the CLI drive it through `channel.py`'s pipe.

Frames and units: world = robot base unless `T_world_base` says otherwise; SI inside (m, rad, s),
degrees only at the wire (`DobotClient.servoj`).
"""

from pipeline.robot.dispatch.limits import DispatchConfig
from pipeline.robot.dispatch.prepare import dry_run_frames, prepare, prepare_poses, scene_cloud
from pipeline.robot.dispatch.process import DispatchProcess, DispatchProcessError, DispatchState
from pipeline.robot.dispatch.stream import Dispatcher, DispatchRecord

__all__ = ["DispatchConfig", "DispatchProcess", "DispatchProcessError", "DispatchRecord", "DispatchState",
           "Dispatcher", "dry_run_frames", "prepare", "prepare_poses", "scene_cloud"]
