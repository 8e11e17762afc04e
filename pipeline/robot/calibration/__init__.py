"""Camera-to-robot (hand-eye) calibration with a ChArUco board.

- `board.py`: `BoardSpec` and its spec string, the OpenCV board, `detect_view` (corners + PnP).
- `poses.py`: the folder's `poses.json` (image <-> flange pose), read and appended to by captures.
- `handeye.py`: `cv2.calibrateHandEye` then a joint refinement; AX = XB residuals per view.
- `run.py`: `calibrate` over a folder, bad views named and dropped; `write_result` (T_base_cam.txt).
- `render.py`: perspective renders of the board and synthetic sets with known truth (tests, demos).

Eye-to-hand: the camera is fixed, the board rides on the flange; the answer is T_base_cam.
Eye-in-hand: the camera rides on the flange, the board is fixed; the answer is T_flange_cam.
"""

from pipeline.robot.calibration.board import (
           BoardSpec,
           ViewDetection,
           detect_view,
           parse_board_spec,
)
from pipeline.robot.calibration.handeye import (
           MODES,
           HandEyeSolution,
           robot_world_hand_eye,
           solve,
)
from pipeline.robot.calibration.poses import (
           POSES_FILE,
           PoseEntry,
           append_view,
           read_poses,
           write_poses,
)
from pipeline.robot.calibration.run import (
           CalibrationConfig,
           CalibrationResult,
           ViewReport,
           calibrate,
           write_result,
)

__all__ = ["MODES", "POSES_FILE", "BoardSpec", "CalibrationConfig", "CalibrationResult", "HandEyeSolution",
           "PoseEntry", "ViewDetection", "ViewReport", "append_view", "calibrate", "detect_view", "parse_board_spec",
           "read_poses", "robot_world_hand_eye", "solve", "write_poses", "write_result"]
