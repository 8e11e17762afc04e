"""The load under which a dispatch is measured (`bench dispatch`) and tested (tests/robot/test_dispatch_under_load.py).

- `SimProcess`: the simulated controller in a process of its own, standing in for the arm (a real
  controller is another machine: the load on this one must not slow its feedback). It timestamps every
  Stop() / EmergencyStop(1) it receives with `time.monotonic()` (one clock for all processes of a host),
  and can be killed to cut the link.
- `busy_load(n)`: n processes that spin (both cores busy on a 2-core machine).
- `WsBrowsers`: n websocket clients of a viser server, as n browsers are for the app; `click` presses
  a GUI button from one of them the way a page does (a GuiUpdateMessage over its websocket).
- `sweep_prepared`: a pre-flighted plan of about a given duration (grasp, sweep left-right, release).
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from contextlib import contextmanager

import numpy as np

from pipeline.robot.dispatch import DispatchConfig, prepare_poses
from pipeline.robot.dispatch.channel import raise_priority
from pipeline.robot.simulator import HOME_Q_RAD

STOP_TEXTS = ("Stop()", "EmergencyStop(1)")


def _sim_main(conn, host: str, q0_rad) -> None:
    """The body of `SimProcess`: serve the controller, answer the parent's queries until closed."""
    from pipeline.robot.simulator import SimController  # heavy: the controller lives in the child only

    stops: list[tuple[float, str]] = []
    lock = threading.Lock()

    def on_request(text: str, reply: str) -> None:
        if text in STOP_TEXTS:
            with lock:
                stops.append((time.monotonic(), text))

    priority = raise_priority(True)  # the arm is not subject to this machine's load
    try:
        sim = SimController(host, q0_rad=q0_rad, on_request=on_request).start()
    except OSError as e:
        conn.send(("ready", False, str(e)))
        return
    conn.send(("ready", True, priority))
    try:
        while True:
            try:
                op, *args = conn.recv()
            except (EOFError, OSError):
                return
            if op == "stops":
                with lock:
                    conn.send(list(stops))
            elif op == "snapshot":
                s = sim.state_snapshot()
                conn.send({"q_rad": np.asarray(s.q_rad), "moving": bool(s.moving), "robot_mode": int(s.robot_mode)})
            elif op == "set_joints":
                sim.set_joints(args[0])
                conn.send(True)
            elif op == "close":
                conn.send(True)
                return
    finally:
        sim.stop()


class SimProcess:
    """A simulated controller on `host` (fixed ports 29999/30004) in its own process."""

    def __init__(self, host: str, q0_rad=HOME_Q_RAD) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._lock = threading.Lock()
        self.host = host
        self.proc = ctx.Process(target=_sim_main, args=(child, host, np.asarray(q0_rad, dtype=np.float64)),
                                name=f"emboalign-sim-{host}", daemon=True)
        self.proc.start()
        child.close()
        if not self._conn.poll(60):
            self.kill()
            raise RuntimeError(f"the simulated controller on {host} did not start")
        _, ok, text = self._conn.recv()
        if not ok:
            self.kill()
            raise OSError(f"the simulated controller cannot listen on {host}: {text}")
        self.priority = text

    def _ask(self, *msg):
        with self._lock:
            self._conn.send(msg)
            return self._conn.recv()

    def stops(self) -> list[tuple[float, str]]:
        """Every Stop() / EmergencyStop(1) received so far: (time.monotonic(), text)."""
        return self._ask("stops")

    def snapshot(self) -> dict:
        """The controller's joints (rad), whether it moves, its RobotMode."""
        return self._ask("snapshot")

    def set_joints(self, q_rad) -> None:
        """Place the arm (halting any motion)."""
        self._ask("set_joints", np.asarray(q_rad, dtype=np.float64))

    def kill(self) -> None:
        """Kill the controller now (SIGKILL): its sockets close, as when a cable is pulled and the far
        end resets."""
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)

    def close(self) -> None:
        """Stop the controller (killed if it does not exit)."""
        if self.proc.is_alive():
            try:
                self._ask("close")
            except (OSError, EOFError):
                pass
            self.proc.join(timeout=5)
        self.kill()
        self._conn.close()

    def __enter__(self) -> SimProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _spin(stop) -> None:
    while not stop.is_set():
        for _ in range(100_000):
            pass


@contextmanager
def busy_load(n: int):
    """n processes that keep one core each busy, for the duration of the block."""
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    procs = [ctx.Process(target=_spin, args=(stop,), name=f"emboalign-busy-{i}", daemon=True) for i in range(n)]
    for p in procs:
        p.start()
    try:
        yield procs
    finally:
        stop.set()
        for p in procs:
            p.join(timeout=3)
            if p.is_alive():
                p.kill()
                p.join(timeout=2)


class WsBrowsers:
    """n websocket clients of the viser server on `port` (each reads every message, as a page does)."""

    def __init__(self, port: int, n: int) -> None:
        import viser  # heavy: the viewer, only where browsers are emulated
        from websockets.sync.client import connect  # heavy: only where browsers are emulated

        self._stop = threading.Event()
        self.received = [0] * n
        self.conns = [connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                              max_size=None, open_timeout=20) for _ in range(n)]
        for c in self.conns:  # a page's first camera message is what makes viser call on_client_connect
            c.send(_encode(_camera_message()))
        self._threads = [threading.Thread(target=self._read, args=(i,), daemon=True, name=f"ws-browser-{i}")
                         for i in range(n)]
        for th in self._threads:
            th.start()

    def _read(self, i: int) -> None:
        conn = self.conns[i]
        while not self._stop.is_set():
            try:
                conn.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # closed
                return
            self.received[i] += 1

    def click(self, i: int, uuid: str) -> float:
        """Press the button `uuid` from browser i (a GuiUpdateMessage, as the page sends); returns the
        time.monotonic() at which it was sent."""
        from viser._messages import GuiUpdateMessage  # heavy: viser's wire format, only where browsers are emulated

        payload = _encode(GuiUpdateMessage(uuid, {"value": True}))
        t = time.monotonic()
        self.conns[i].send(payload)
        return t

    def close(self) -> None:
        """Close every connection."""
        self._stop.set()
        for c in self.conns:
            try:
                c.close()
            except Exception:
                pass
        for th in self._threads:
            th.join(timeout=2)


def _encode(message) -> bytes:
    import msgspec  # heavy: viser's wire format, only where browsers are emulated

    return msgspec.msgpack.encode(message.as_serializable_dict())


def _camera_message():
    from viser._messages import ViewerCameraMessage  # heavy: viser's wire format, as above

    return ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, -1.5, 1.0), fov=1.0, near=0.01, far=100.0,
                               image_height=720, image_width=1280, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))


def _down_pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # gripper pointing down
    T[:3, 3] = (x, y, z)
    return T


GRASP = _down_pose(0.40, 0.0, 0.08)


def sweep_prepared(model, q_current, seconds: float, config: DispatchConfig = DispatchConfig()):
    """A plan (pre-flight passed) of at least `seconds`: grasp at (0.40, 0, 0.08) m, sweep y in +-0.15 m
    at z = 0.15 m, release, retreat. Its length grows in half sweeps until it lasts `seconds`."""
    sweeps, prepared = 0.25, None
    while prepared is None or prepared.plan.duration_s < seconds:
        s = np.linspace(0, sweeps, max(3, int(24 * sweeps) + 1))
        traj = np.stack([_down_pose(0.40, 0.15 * np.sin(np.pi * a), 0.15) for a in s])
        prepared = prepare_poses(GRASP, traj, model, q_current, config, calibrated=True)
        if not prepared.preflight.ok:
            raise RuntimeError("the sweep plan fails its pre-flight: "
                               + "; ".join(f"{c.name}: {c.detail}" for c in prepared.preflight.failures))
        sweeps += 0.5
    return prepared


def pregrasp_q(model, config: DispatchConfig = DispatchConfig()) -> np.ndarray:
    """Joints at the sweep plan's pre-grasp pose (start the controller there: no long approach)."""
    p = sweep_prepared(model, HOME_Q_RAD, 0.0, config).plan
    k = next(i for i, s in enumerate(p.segment) if p.segment_names[s] != "approach")
    return p.q[k].copy()
