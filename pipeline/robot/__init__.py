"""The robot end of the pipeline: a Dobot Nova 2 driven over its TCP/IP V4 protocol, simulated or real.
SI units inside (m, rad, s); mm and degrees only at the wire.

- `model.py` (+ `nova2.urdf`): `Nova2Model`, FK / IK / link poses through pinocchio; joint limits.
- `frames.py`: SI poses <-> the wire's (x, y, z mm, rx, ry, rz deg); the gripper's tool transform.
- `plan.py`: the trial's program of segments, its time-parametrised joint plan and the pre-flight;
  `timing.py`: the time parametrisation (TOPP-RA under joint speed, acceleration and TCP speed limits).
- `setup.py`: `RobotSetup`, the arm's tool, base and joint limits from a config file and flags.
- `calibration/`: hand-eye calibration from ChArUco views and flange poses (`emboalign-viz calibrate`).
- `protocol.py`: the dashboard's text requests and replies; `codes.py`: RobotMode, ErrorIDs, alarms;
  `feedback.py`: the 1440-byte real-time feedback packet.
- `client.py`: `DobotClient`, dashboard commands and the feedback stream, with time-outs everywhere.
- `dispatch/`: prepare a trial, stream it with ServoJ under watch (`Dispatcher`) in a process of its own
  (`DispatchProcess`), what happened.
- `simulator/`: `SimController`, a simulated controller serving the real protocol on loopback.
- `sim_loop.py`: the embedded tabletop's grasped object following the simulated arm live.

The judge of an executed dispatch is `pipeline.execute.execution_from_dispatch`.
"""
