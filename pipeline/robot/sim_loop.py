"""Closing the loop live on the simulated controller: the embedded tabletop's grasped object follows the
gripper while tool DO1 is on, so the world state can be read during a dispatch and after it.

The success check of a trial stays `pipeline.execute.execution_from_dispatch` (the tabletop's own
`execute` over the executed joint stream); this follower is the live view of the same rule (hold from
close to open, the pose reached at close is the grasp) for the UI and for tests.
"""

from __future__ import annotations

import threading

import numpy as np

from pipeline.robot.model import Nova2Model
from pipeline.robot.simulator import SimController
from pipeline.sim._execute import grasp_holds
from pipeline.sim._motion import settle


class TabletopFollower:
    """Object poses of a tabletop world driven by a SimController's `on_step` hook (thread-safe).

    Object frames as in `pipeline.sim` (world = robot base). `T_world_base` places the robot.
    """

    def __init__(self, world, object_name: str, model: Nova2Model | None = None, T_world_base=None):
        self.world = world
        self.object_name = object_name
        self.model = model or Nova2Model()
        self.T_world_base = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
        self._g = world.index(object_name)
        self._lock = threading.Lock()
        self._poses = world.initial_poses().copy()
        self._T_tcp_obj: np.ndarray | None = None
        self._tool_on = False
        self.events: list[tuple[float, str, str]] = []  # (t, "close" | "open", what happened)
        self._previous = None
        self._sim: SimController | None = None

    @property
    def held(self) -> bool:
        """Whether the object is held now."""
        with self._lock:
            return self._T_tcp_obj is not None

    def poses(self) -> np.ndarray:
        """(M, 4, 4) current object poses, in `world.object_names` order."""
        with self._lock:
            return self._poses.copy()

    def pose(self, name: str | None = None) -> np.ndarray:
        """(4, 4) current pose of one object (the grasped one by default)."""
        with self._lock:
            return self._poses[self.world.index(name or self.object_name)].copy()

    def on_step(self, t: float, q_rad: np.ndarray, tool_do_bits: int) -> None:
        """The SimController hook: (seconds since start, joints rad (6,), tool DO bits)."""
        if self._previous is not None:
            self._previous(t, q_rad, tool_do_bits)
        on = bool(tool_do_bits & 1)
        T_tcp = self.T_world_base @ self.model.fk(q_rad)
        with self._lock:
            if on and not self._tool_on:
                self._close(t, T_tcp)
            elif not on and self._tool_on:
                self._open(t)
            self._tool_on = on
            if self._T_tcp_obj is not None:
                self._poses[self._g] = T_tcp @ self._T_tcp_obj

    def _close(self, t: float, T_tcp: np.ndarray) -> None:
        holds, _, why = grasp_holds(self.world, self.object_name, T_tcp, self._poses[self._g])
        if holds:
            self._T_tcp_obj = np.linalg.inv(T_tcp) @ self._poses[self._g]
        self.events.append((t, "close", why))

    def _open(self, t: float) -> None:
        if self._T_tcp_obj is not None:
            self._T_tcp_obj = None
            self._poses[self._g] = settle(self.world, self._poses, self._g)
            self.events.append((t, "open", f"released {self.object_name}"))
        else:
            self.events.append((t, "open", "nothing held"))

    def detach(self) -> None:
        """Put back the hook that was there before."""
        if self._sim is not None:
            self._sim.on_step = self._previous
            self._sim = None


def attach_tabletop(sim: SimController, world, grasp, model: Nova2Model | None = None,
                    T_world_base=None) -> TabletopFollower:
    """Make the grasped object of `world` follow the simulated arm's TCP while tool DO1 is on.

    Args:
        sim: the simulated controller (its `on_step` hook is taken; an earlier hook is still called).
        world: the embedded tabletop's WorldSpec.
        grasp: the trial's Grasp (its object_name is the object that can be held).
        model: the arm with the gripper TCP (default `Nova2Model()`); the controller's own model may
            have no tool.

    Returns:
        The follower: `poses()`, `pose(name)`, `held`, `events`, `detach()`.
    """
    follower = TabletopFollower(world, grasp.object_name, model, T_world_base)
    follower._previous = sim.on_step
    follower._sim = sim
    sim.on_step = follower.on_step
    return follower
