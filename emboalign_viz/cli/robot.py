"""`emboalign-viz robot-sim | dispatch`: a simulated Dobot controller, and a stored trial sent to a Dobot.

`dispatch_session` is what `dispatch` calls and what tests call directly. It opens the session,
prepares the trial from the robot's current joints, prints the pre-flight, and only when armed sends
it; the result is stored as a new version of the session's "execute" stage (backend "dobot:<host>"),
plus a verdict when there was a success check to make. The arm's tool, base and joint limits come from
a `RobotSetup` (`--robot-config`, `--tool-offset`, `--T-world-base`; see `pipeline.robot.setup`).
"""

from __future__ import annotations

import ipaddress
import socket
import sys
import time
from pathlib import Path
from typing import Any, Callable

from emboalign_viz.app.restore import session_base, trial_from_session
from emboalign_viz.cli.common import UsageError, print_json
from emboalign_viz.store import Session
from pipeline.execute.base import verdict_word
from pipeline.execute.controller import execution_from_dispatch

# Modules, not names: tests replace `dispatch.DispatchConfig` and `simulator.robot_sim_main`.
from pipeline.robot import dispatch, simulator
from pipeline.robot.client import DobotConnectionError, DobotTimeout
from pipeline.robot.setup import RobotSetup, check_setup_limits, load_robot_setup, read_pose_file


def cmd_robot_sim(args) -> int:
    """Serve the simulated controller until Ctrl-C."""
    return simulator.robot_sim_main(args.host, args.dashboard_port, args.feedback_port)


def cmd_dispatch(args) -> int:
    """Pre-flight a stored session's trial on a controller and, with --arm, send it (exit 1 unless it passed)."""
    if not args.session_dir.is_dir():
        raise UsageError(f"{args.session_dir}: no such session directory")
    setup = load_robot_setup(args.robot_config, tool_offset=args.tool_offset, T_world_base=args.T_world_base)
    T_base_cam = None
    if args.T_base_cam is not None:
        if setup.base_given:
            raise UsageError("--T-base-cam places the robot in a camera-framed session; do not also give a base "
                             "(--T-world-base or the robot config's [base])")
        T_base_cam = read_pose_file(args.T_base_cam, "T_base_cam", 10.0)
    try:
        result = dispatch_session(args.session_dir, args.host, arm=args.arm, dashboard_port=args.dashboard_port,
                                  feedback_port=args.feedback_port, source=args.source, setup=setup,
                                  T_base_cam=T_base_cam, out=lambda line: sys.stdout.write(line + "\n"))
    except (DobotConnectionError, DobotTimeout) as e:
        raise UsageError(f"cannot reach the controller: {e}")
    if args.json:
        print_json(result)
    if not args.arm:
        return 0 if result["preflight"]["ok"] else 1
    return 0 if result["outcome"] == "completed" else 1


def default_source(host: str) -> str:
    """"simulated-controller" for a loopback host (the `robot-sim` simulator), else "real-robot"."""
    try:
        addr = ipaddress.ip_address(socket.gethostbyname(host))
    except (OSError, ValueError):
        return "real-robot"
    return "simulated-controller" if addr.is_loopback else "real-robot"


def _check_lines(prepared) -> list[str]:
    return [f"  [{'ok' if c.ok else 'FAIL'}] {c.name}: {c.detail}" for c in prepared.preflight.checks]


def _wait_record(link) -> Any:
    """The dispatch's record; Ctrl-C stops the arm first (the streaming process ignores Ctrl-C itself)."""
    try:
        record = link.wait()
    except KeyboardInterrupt:
        link.stop()
        record = link.wait(10.0)
    if record is None:
        raise DobotConnectionError(link.state().error or "the dispatch ended without a record")
    return record


def dispatch_session(path: Path, host: str, *, arm: bool = False, dashboard_port: int = 29999,
                     feedback_port: int = 30004, source: str | None = None, config=None,
                     setup: RobotSetup | None = None, T_base_cam=None,
                     out: Callable[[str], None] = print) -> dict[str, Any]:
    """Prepare (and with `arm`, send) the trial of the session at `path` to the controller at `host`.

    Args:
        source: the verdict source, "simulated-controller" or "real-robot" (default by `default_source`).
            Only a simulated controller on an embedded-tabletop session is judged by the tabletop.
        config: a `DispatchConfig` (default limits).
        setup: the arm's tool, base and joint limits (default `RobotSetup()`: the tabletop gripper,
            world = robot base, the Nova 2's own limits).
        T_base_cam: (4, 4) for a camera-framed session: the camera in the robot base (from `calibrate`).

    Returns:
        A JSON-able summary: preflight checks, what would be sent, and when sent the outcome, the
        stored execute version and the verdict.
    """
    config = config or dispatch.DispatchConfig()
    source = source or default_source(host)
    session = Session.load(Path(path))
    trial = trial_from_session(session)
    setup = setup or RobotSetup()
    model = setup.model()
    result: dict[str, Any] = {"session": str(session.path), "host": host, "armed": bool(arm), "source": source,
                              "setup": setup.describe()}
    try:
        T_world_base, calibrated, why = session_base(session, trial, setup, T_base_cam)
        result["calibration"] = why
        # The link is held by a dedicated streaming process (real-time where permitted), as in the app.
        with dispatch.DispatchProcess(host, dashboard_port, feedback_port, model=model, config=config) as link:
            q_now = link.latest_feedback(1.0).q_actual_rad
            prepared = dispatch.prepare(trial, model, q_now, config, calibrated=calibrated, T_world_base=T_world_base)
            prepared = check_setup_limits(prepared, setup)
            out(f"dispatch {session.path.name} -> dobot:{host} ({source})")
            for line in setup.describe():
                out("  " + line)
            out(f"  calibration: {why}")
            for line in prepared.summary:
                out("  " + line)
            out("pre-flight:")
            for line in _check_lines(prepared):
                out(line)
            result["summary"] = list(prepared.summary)
            result["preflight"] = {"ok": prepared.preflight.ok, "checks": [
                {"name": c.name, "ok": c.ok, "detail": c.detail, "waypoint": c.waypoint}
                for c in prepared.preflight.checks]}
            if not arm:
                out("not armed: nothing sent (add --arm to send)")
                result["outcome"] = None
                return result
            out(f"streaming process: {link.priority}")
            t0 = time.perf_counter()
            link.run(prepared, armed=True, on_progress=lambda f, msg: out(f"  {f * 100:5.1f} %  {msg}"))
            record = _wait_record(link)
            duration = time.perf_counter() - t0
    finally:
        trial.close()
    out(f"outcome: {record.outcome}: {record.reason}")
    result.update(outcome=record.outcome, reason=record.reason,
                  max_tracking_error_rad=record.max_tracking_error_rad, n_sent=int(len(record.t_sent)))
    if record.outcome == "refused":
        return result
    world = trial.world if source == "simulated-controller" else None
    execution = execution_from_dispatch(trial, record, source, world, model=model)
    saved = session.save_output(
        "execute", execution, backend=f"dobot:{host}", duration_s=duration,
        params={"host": host, "source": source, "servo_period_s": config.servo_period_s,
                "max_tracking_error_rad": config.max_tracking_error_rad, "robot_setup": setup.to_config(),
                "T_world_base": T_world_base.tolist()},
        note=f"dispatch {record.outcome}: {record.reason}")
    result["execute_version"] = saved.version
    verdict = execution.verdict
    result["verdict"] = {"success": verdict.success, "source": verdict.source, "reason": verdict.reason,
                         "judged": bool(verdict.details.get("judged", False))}
    if verdict.details.get("judged", False):
        opt = session.latest_record("optimize", "done")
        result["verdict_index"] = session.add_verdict(verdict, author=f"dobot:{host}",
                                                      trajectory_version=None if opt is None else opt.version)
    out(f"verdict: {verdict_word(verdict)} ({verdict.source}): {verdict.reason}"
        if result["verdict"]["judged"] else f"verdict: {verdict.reason}")
    return result
