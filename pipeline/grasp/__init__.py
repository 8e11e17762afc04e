"""The grasp stage (paper Sec. III-C): the gripper pose T_world_grasp on the object the program grasps.

- `base.py`: the `GraspBackend` Protocol, the stage function `grasp_program_object`, `grasp_object`
  and `object_points` (an object's points from its mask and the observation depth).
- `embedded.py`: `AntipodalGrasp` (`AntipodalConfig`), an analytic antipodal sampler.
- `contact_graspnet.py`: `ContactGraspNetAdapter` (`ContactGraspNetConfig`), a hand-installed
  Contact-GraspNet-style predictor.

`BACKENDS` maps each `--grasp` name to where its class lives ("module:Class"); importing this package
loads no model.
"""

from pipeline.grasp.base import GraspBackend, GraspError, grasp_object, grasp_program_object, object_points
from pipeline.grasp.embedded import AntipodalConfig, AntipodalGrasp

BACKENDS: dict[str, str] = {
    "embedded": "pipeline.grasp.embedded:AntipodalGrasp",
    "contact-graspnet": "pipeline.grasp.contact_graspnet:ContactGraspNetAdapter",
}

__all__ = [
    "BACKENDS",
    "AntipodalConfig",
    "AntipodalGrasp",
    "GraspBackend",
    "GraspError",
    "grasp_object",
    "grasp_program_object",
    "object_points",
]
