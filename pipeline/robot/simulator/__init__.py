"""A simulated Dobot Nova 2 controller (firmware V4) serving the real TCP/IP protocol on loopback.

It keeps a small controller state machine (power, enable, alarms, e-stop, pause), a queue of motions
with queue ids and the joint state, moved at the published joint speed (135 deg/s) scaled by
SpeedFactor and `v`. Poses on the wire are the flange pose (tool 0).

Under ServoJ the arm follows the commanded targets with a limited joint acceleration
(`motion.SERVO_QDD_MAX`), so a stream that asks for more shows tracking error. Simplifications:
MovJ/MovL run constant-velocity joint profiles (no acceleration phase; `a`, `cp`, `aheadtime`, `gain`
are checked for range and otherwise ignored); user/tool frames other than 0 are identity; PowerOn is
immediate.

- `server.py`: `SimController`, the dashboard and feedback servers and the tick thread; `robot_sim_main`.
- `commands.py`: the command table, which state accepts which command, the reply line.
- `args.py`: the argument checks of the commands and the ErrorIDs they answer.
- `controller.py`: `ControllerState`, the state machine and its feedback packet; `HOME_Q_RAD`.
- `motion.py`: queued commands and the joint paths they become (MovJ, ServoJ, MovL sampling).
"""

from pipeline.robot.simulator.controller import HOME_Q_RAD
from pipeline.robot.simulator.server import SimController, robot_sim_main, start_on_free_loopback

__all__ = ["HOME_Q_RAD", "SimController", "robot_sim_main", "start_on_free_loopback"]
