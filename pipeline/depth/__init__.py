"""The depth-and-lifting stage (paper Sec. III-B, steps (ii)-(iv)): 2D tracks lifted into the world.

- `base.py`: the `VideoDepth` Protocol and the stage function `lift_rollout`.
- `lifting.py`: the affine fit (alpha, beta) to the observation depth, back-projection, depth sampling.
- `completion.py`: what a keypoint no longer seen is doing (occluded, vanished, held).
- `rigid.py`: each object's motion fitted in 3D from a tracker's support points, carrying its keypoints.
- `calibration.py`: turning a relative inverse-depth video into metres (tied frames, one affine map).
- `embedded.py`: `EmbeddedDepth` (`EmbeddedDepthConfig`), the simulator's depth under an unknown affine map.
- Real backends, one file each: `depth_anything.py` (`DepthAnythingV2Depth`), `files.py` (`FileDepth`),
  `command.py` (`ExternalVideoDepth`).

`BACKENDS` maps each `--depth` name to where its class lives ("module:Class"); importing this package
loads no model.
"""

from pipeline.depth.base import VideoDepth, lift_rollout
from pipeline.depth.embedded import EmbeddedDepth, EmbeddedDepthConfig

BACKENDS: dict[str, str] = {
    "embedded": "pipeline.depth.embedded:EmbeddedDepth",
    "depth-anything": "pipeline.depth.depth_anything:DepthAnythingV2Depth",
    "files": "pipeline.depth.files:FileDepth",
    "command": "pipeline.depth.command:ExternalVideoDepth",
}

__all__ = ["BACKENDS", "EmbeddedDepth", "EmbeddedDepthConfig", "VideoDepth", "lift_rollout"]
