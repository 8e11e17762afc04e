"""The execute stage: run the final trajectory and judge it.

The embedded tabletop executes it kinematically (`embedded.py`); a dispatch to the simulated or the real
Nova 2 controller is judged from the joint stream it executed (`controller.py`).
"""

from pipeline.execute.controller import execution_from_dispatch
from pipeline.execute.embedded import TabletopExecutor
