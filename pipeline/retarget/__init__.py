"""The retarget stage (paper Sec. III-C): xi0 from a lifted rollout, xi0_t = T_obj_t T_grasp.

- `rigid.py`: the stage function `retarget(track3d, object_kp, grasp)`, a per-frame rigid fit
  (`kabsch`) of the grasped object's keypoints, smoothed, carrying the grasp along; `describe_fit`
  says how well it fitted (the largest finite residual, and the frames without a fit apart).

The method has no backend to choose; `BACKENDS` maps the name its results are recorded with to where
it lives ("module:function").
"""

from pipeline.retarget.rigid import describe_fit, kabsch, retarget

BACKENDS: dict[str, str] = {"kabsch": "pipeline.retarget.rigid:retarget"}

__all__ = ["BACKENDS", "describe_fit", "kabsch", "retarget"]
