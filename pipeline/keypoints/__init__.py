"""The keypoints stage (paper Sec. III-A): numbered 3D keypoints on the objects, and the image the VLM sees.

- `proposal.py`: the stage function `propose_keypoints(observation, KeypointConfig(), ctx)` (samples on
  each instance mask, lifted with the observation depth, numbered left to right like ReKep) and
  `annotate_keypoints`, which draws the numbered image. It is the only proposer, so there is no
  backend Protocol; its results are recorded as "embedded:mask-proposal".
- `edits.py`: the user's edits (move, add, delete, renumber), each a new `Keypoints` version.

`BACKENDS` maps the proposer's name to where it lives ("module:function").
"""

from pipeline.keypoints.edits import KeypointEditError
from pipeline.keypoints.proposal import KeypointConfig, annotate_keypoints, propose_keypoints

BACKENDS: dict[str, str] = {"embedded": "pipeline.keypoints.proposal:propose_keypoints"}

__all__ = ["BACKENDS", "KeypointConfig", "KeypointEditError", "annotate_keypoints", "propose_keypoints"]
