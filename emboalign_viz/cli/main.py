"""`emboalign-viz`: a thin layer over functions that the tests call directly."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline.core.config import FALLBACKS, SCOPE_MODES, TASKS


class UsageError(Exception):
    """Bad input from the command line: printed without a traceback, exit code 2."""


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="stack", help=f"one of: {', '.join(TASKS)} (default stack)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--store", type=Path, default=None, help="session store (default ./sessions or $EMBOALIGN_SESSIONS)")
    p.add_argument("--n", type=int, default=None, help="number of rollouts N (default 16)")
    p.add_argument("--frames", type=int, default=None, help="frames per rollout T (default 48)")
    p.add_argument("--eps", type=float, default=None, help="selection threshold on the spatial cost")
    p.add_argument("--lam", type=float, default=None, help="lambda of Eq. 6")
    p.add_argument("--fallback", choices=FALLBACKS, default=None,
                   help="when no rollout passes: none (stop) or min-cost (take the cheapest)")
    p.add_argument("--lift-all", action="store_true", help="lift every rollout, not only until one passes")
    p.add_argument("--use-diagnostics", action="store_true",
                   help="also reject on first-frame consistency and camera motion")
    p.add_argument("--scope", choices=SCOPE_MODES, default=None,
                   help="scoped: goal/path as written (default); uniform: Eq. 2 literally")
    p.add_argument("--program", type=Path, default=None, help="a constraint program (.py) or ReKep folder to use")
    p.add_argument("--no-rerun", action="store_true", help="do not write recording.rrd")
    add_backend_options(p)


def add_backend_options(p: argparse.ArgumentParser, depth_flag: str = "--depth") -> None:
    """--plausibility / --tracker / --depth / --video / --vlm / --device (pipeline/backends.py)."""
    g = p.add_argument_group("backends", "which backend runs a stage (default: the embedded one); "
                                         "see docs/models.md")
    g.add_argument("--plausibility", default=None, metavar="NAME", help="embedded | vjepa2[:CHECKPOINT]")
    g.add_argument("--tracker", default=None, metavar="NAME", help="embedded | cotracker3[:REPO_DIR] (CC BY-NC)")
    g.add_argument(depth_flag, dest="depth_backend", default=None, metavar="NAME",
                   help="embedded | depth-anything[:CHECKPOINT] | files:DIR | command:TEMPLATE")
    g.add_argument("--video", default=None, metavar="NAME", help="embedded | folder:DIR | wan[:MODEL_DIR] | command:TEMPLATE")
    g.add_argument("--vlm", default=None, metavar="NAME", help="embedded | openai[:MODEL] (EMBOALIGN_VLM_* env)")
    g.add_argument("--grasp", default=None, metavar="NAME",
                   help="embedded (antipodal) | contact-graspnet:MODULE:FUNCTION (a hand-installed predictor)")
    g.add_argument("--device", default=None, help="torch device of the real backends (default cpu)")


def backend_choice_from_args(args):
    """The BackendChoice the flags ask for (UsageError on a bad name)."""
    from pipeline.graph.backends import BackendChoice

    picked = {k: getattr(args, a) for k, a in (("plausibility", "plausibility"), ("tracking", "tracker"),
                                                ("depth", "depth_backend"), ("video", "video"), ("vlm", "vlm"),
                                                ("grasp", "grasp"), ("device", "device")) if getattr(args, a, None)}
    try:
        return BackendChoice(**picked).validate()
    except ValueError as e:
        raise UsageError(str(e))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="emboalign-viz",
        description="Visual debugger for the EmboAlign pipeline (video rollouts + constraints).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run every stage headless on the embedded tabletop and store a session")
    _add_run_options(p)
    p.add_argument("--json", action="store_true", help="end with one JSON object on the last stdout line")

    p = sub.add_parser("demo", help="a fresh session on the embedded tabletop, served in the browser")
    p.add_argument("--task", default="stack", choices=TASKS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--store", type=Path, default=None)
    p = sub.add_parser("open", help="serve a stored session in the browser")
    p.add_argument("session_dir", type=Path)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--rollout", type=int, default=None, help="select this rollout on load")
    p.add_argument("--frame", type=int, default=None, help="show this frame on load")
    p = sub.add_parser("app", help="the browser app with a session picker")
    p.add_argument("--store", type=Path, default=None)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)

    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="bench", required=True)
    b = bsub.add_parser("tasks", help="the component ablation over the six tasks + selection statistics")
    b.add_argument("--trials", type=int, default=3, help="trials per task (default 3)")
    b.add_argument("--tasks", default=",".join(TASKS), help="comma-separated subset of tasks")
    b.add_argument("--n", type=int, default=None, help="rollouts per trial (default 16)")
    b.add_argument("--frames", type=int, default=None, help="frames per rollout (default 48)")
    b.add_argument("--store", type=Path, default=None)
    b.add_argument("--json", action="store_true")
    b = bsub.add_parser("optimize", help="Eq. 6 solver against plain SLSQP with finite differences")
    b.add_argument("--json", action="store_true")
    b.add_argument("--frames", type=int, default=48)
    b = bsub.add_parser("rescore", help="re-scoring N lifted rollouts after a constraint edit")
    b.add_argument("--json", action="store_true")
    b.add_argument("--n", type=int, default=32)
    b.add_argument("--frames", type=int, default=48)
    b = bsub.add_parser("viewer", help="the app: Apply -> costs in the browser; time slider -> scene (headless Chromium)")
    b.add_argument("--json", action="store_true")
    b.add_argument("--n", type=int, default=16)
    b.add_argument("--frames", type=int, default=48)

    p = sub.add_parser("constraints", help="constraint programs")
    csub = p.add_subparsers(dest="constraints", required=True)
    c = csub.add_parser("check", help="compile a program and evaluate every constraint once")
    c.add_argument("program", type=Path, help="a .py program or a ReKep folder")
    c.add_argument("--keypoints", type=Path, default=None, help="JSON K x 3 list of keypoint positions (metres)")
    c.add_argument("--ee", default=None, help="end effector position x,y,z (default: the first keypoint)")
    c.add_argument("--json", action="store_true")
    c = csub.add_parser("export-rekep", help="write a program as a ReKep folder")
    c.add_argument("program", type=Path)
    c.add_argument("folder", type=Path)

    p = sub.add_parser("report", help="success tables and failure-mode breakdown of annotated sessions")
    p.add_argument("--store", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None, help="output folder (default STORE/report)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--task", action="append", default=None, help="only this task (repeatable)")
    p.add_argument("--tag", action="append", default=None, help="only sessions with this tag (repeatable)")
    p.add_argument("--author", action="append", default=None, help="only this annotator (repeatable)")
    p.add_argument("--include-benchmark", action="store_true", help="mix benchmark sessions into the main tables")

    p = sub.add_parser("robot-sim", help="serve a simulated Dobot Nova 2 controller (TCP/IP V4) until Ctrl-C")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--dashboard-port", type=int, default=29999)
    p.add_argument("--feedback-port", type=int, default=30004)
    p = sub.add_parser("dispatch", help="pre-flight a stored session's trial on a Dobot; send it only with --arm")
    p.add_argument("session_dir", type=Path)
    p.add_argument("--host", required=True, help="the controller's address (robot-sim: 127.0.0.1)")
    p.add_argument("--dashboard-port", type=int, default=29999)
    p.add_argument("--feedback-port", type=int, default=30004)
    p.add_argument("--arm", action="store_true", help="send the trial (without it only the pre-flight runs)")
    p.add_argument("--source", choices=("simulated-controller", "real-robot"), default=None,
                   help="verdict source (default: simulated-controller for a loopback host, else real-robot)")
    p.add_argument("--json", action="store_true", help="end with one JSON object on the last stdout line")

    p = sub.add_parser("import", help="make a session from a real RGB-D scene on disk (docs/import.md)")
    p.add_argument("--rgb", type=Path, required=True, help="RGB image (PNG or JPEG)")
    p.add_argument("--depth", type=Path, required=True, help="depth image registered to the RGB pixels")
    p.add_argument("--depth-format", choices=("png-mm", "npy-m", "raw-u16-mm"), default="png-mm",
                   help="png-mm: 16-bit PNG in mm (default); npy-m: float .npy in metres; raw-u16-mm: needs --size")
    p.add_argument("--size", default=None, help="WIDTHxHEIGHT of raw depth, e.g. 640x480")
    p.add_argument("--intrinsics", type=Path, required=True, help="3x3 K as text or JSON (K, or fx fy cx cy)")
    p.add_argument("--extrinsics", type=Path, default=None,
                   help="4x4 camera-to-robot-base matrix (text or JSON); without it the session is camera-framed")
    p.add_argument("--instruction", required=True, help="the language instruction")
    p.add_argument("--rollouts", type=Path, default=None, help="folder of rollout videos (mp4/avi/webm/mov)")
    p.add_argument("--rollout-depth", type=Path, default=None,
                   help="folder of per-rollout depth (a folder of per-frame .npy/.png or one (T,H,W) .npy each)")
    p.add_argument("--frames", type=int, default=None, help="frames per rollout T after resampling (default 48)")
    p.add_argument("--masks", type=Path, nargs="+", action="extend", default=[],
                   help="instance masks: label PNGs (integer ids) or one binary PNG per object (name = stem)")
    p.add_argument("--constraints", type=Path, default=None, help="a constraint program (.py) or ReKep folder")
    p.add_argument("--sam", type=Path, default=None, metavar="PROMPTS.json",
                   help='masks from SAM / SAM2 prompted by [{"name", "box" | "points"}] (instead of --masks)')
    p.add_argument("--sam-checkpoint", default=None, help="SAM / SAM2 weights: local folder or HF cache id")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--store", type=Path, default=None)
    p.add_argument("--json", action="store_true", help="end with one JSON object on the last stdout line")
    add_backend_options(p, depth_flag="--depth-backend")  # --depth is the observation's depth file here

    p = sub.add_parser("gpu-check", help="run each real model backend on a GPU and print throughput "
                                         "(skips cleanly without a GPU)", add_help=False)
    p.add_argument("gpu_args", nargs=argparse.REMAINDER, help="options of emboalign_viz/gpu_check.py (--help)")

    p = sub.add_parser("session", help="sessions on disk")
    ssub = p.add_subparsers(dest="session", required=True)
    s = ssub.add_parser("validate", help="check a session directory against the schema")
    s.add_argument("dir", type=Path)
    s = ssub.add_parser("list", help="list the sessions in a store")
    s.add_argument("--store", type=Path, default=None)
    return parser


def _print_json(obj) -> None:
    sys.stdout.write(json.dumps(obj, default=_json_default) + "\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def cmd_run(args) -> int:
    from emboalign_viz.runner import config_from_args, format_summary, run_headless

    cfg = config_from_args(args)
    summary = run_headless(cfg, store=args.store, program=args.program, rerun=not args.no_rerun,
                           quiet_progress=False, backends=backend_choice_from_args(args))
    sys.stdout.write(format_summary(summary) + "\n")
    if args.json:
        _print_json(summary)
    return 0


def cmd_bench(args) -> int:
    if args.bench == "tasks":
        from emboalign_viz.bench.tasks import bench_tasks, format_bench_tasks

        tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
        bad = [t for t in tasks if t not in TASKS]
        if bad:
            raise UsageError(f"--tasks: unknown task(s) {bad}; expected a subset of {', '.join(TASKS)}")
        if args.trials < 1:
            raise UsageError(f"--trials: expected >= 1, got {args.trials}")
        result = bench_tasks(tasks=tasks, trials=args.trials, store=args.store, n_rollouts=args.n,
                             n_frames=args.frames)
        sys.stdout.write(format_bench_tasks(result) + "\n")
        if args.json:
            _print_json(result)
        return 0
    if args.bench == "viewer":
        import contextlib

        from emboalign_viz.bench.viewer import bench_viewer

        if args.json:  # viser prints its banner to stdout; keep stdout one JSON object
            with contextlib.redirect_stdout(sys.stderr):
                result = bench_viewer(args.n, args.frames, out=False)
            _print_json(result)
        else:
            bench_viewer(args.n, args.frames)
        return 0
    if args.bench == "optimize":
        from emboalign_viz.bench.tasks import bench_optimize_cli

        result = bench_optimize_cli(T=args.frames)
    else:
        from emboalign_viz.bench.tasks import bench_rescore_cli

        result = bench_rescore_cli(n=args.n, t=args.frames)
    if args.json:
        _print_json(result)
    else:
        for k, v in result.items():
            sys.stdout.write(f"{k:>14}: {v}\n")
    return 0


def cmd_constraints(args) -> int:
    from pipeline.constraints import check_program

    if args.constraints == "export-rekep":
        from emboalign_viz.runner import export_program_rekep

        export_program_rekep(args.program, args.folder)
        sys.stdout.write(f"wrote {args.folder}\n")
        return 0
    keypoints = None
    if args.keypoints is not None:
        keypoints = _read_keypoints(args.keypoints)
    ee = None
    if args.ee is not None:
        try:
            ee = [float(x) for x in args.ee.split(",")]
        except ValueError:
            ee = []
        if len(ee) != 3:
            raise UsageError(f"--ee: expected three numbers x,y,z in metres, got {args.ee!r}")
    if not args.program.exists():
        raise UsageError(f"{args.program}: no such file or folder (expected a .py program or a ReKep folder)")
    import numpy as np

    report = check_program(args.program, None if keypoints is None else np.asarray(keypoints),
                           None if ee is None else np.asarray(ee))
    if args.json:
        _print_json(report.to_dict())
    else:
        sys.stdout.write(report.format_text() + "\n")
    return 0 if report.ok else 1


def _read_keypoints(path: Path):
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file (expected a JSON K x 3 list of keypoint positions)")
    except json.JSONDecodeError as e:
        raise UsageError(f"{path}: not valid JSON ({e.msg} at line {e.lineno}); expected a K x 3 list")
    if isinstance(data, dict) and "init_keypoint_positions" in data:
        data = data["init_keypoint_positions"]
    ok = isinstance(data, list) and data and all(
        isinstance(r, list) and len(r) == 3 and all(isinstance(x, (int, float)) for x in r) for r in data)
    if not ok:
        raise UsageError(f"{path}: expected a non-empty JSON list of [x, y, z] number triples (metres)")
    return data


def cmd_session(args) -> int:
    from emboalign_viz.store.sessions import SessionStore, validate_main

    if args.session == "validate":
        return validate_main(args.dir, out=lambda line: sys.stdout.write(line + "\n"))
    from emboalign_viz.runner import resolve_store

    store = SessionStore(resolve_store(args.store))
    for row in store.list(include_corrupt=True):
        sys.stdout.write(json.dumps(row.to_dict(), default=_json_default) + "\n")
    return 0


def cmd_app(args) -> int:
    from emboalign_viz.cli import app as app_cli
    try:
        if args.command == "demo":
            app_cli.demo(args.task, args.seed, args.host, args.port, args.store)
        elif args.command == "open":
            app_cli.open_session(args.session_dir, args.host, args.port, rollout=args.rollout, frame=args.frame)
        else:
            app_cli.app(args.store, args.host, args.port)
    except app_cli.PortBusy as e:
        raise UsageError(str(e))
    return 0


def cmd_report(args) -> int:
    from emboalign_viz.report.tables import report_cli
    from emboalign_viz.runner import resolve_store

    return report_cli(store=resolve_store(args.store), out=args.out, json_out=args.json, tasks=args.task,
                      tags=args.tag, authors=args.author, include_benchmark=args.include_benchmark)


def cmd_robot_sim(args) -> int:
    from pipeline.robot.simulator import robot_sim_main

    return robot_sim_main(args.host, args.dashboard_port, args.feedback_port)


def cmd_dispatch(args) -> int:
    from emboalign_viz.cli.dispatch import dispatch_session
    from pipeline.robot.client import DobotConnectionError, DobotTimeout

    if not args.session_dir.is_dir():
        raise UsageError(f"{args.session_dir}: no such session directory")
    try:
        result = dispatch_session(args.session_dir, args.host, arm=args.arm, dashboard_port=args.dashboard_port,
                                  feedback_port=args.feedback_port, source=args.source,
                                  out=lambda line: sys.stdout.write(line + "\n"))
    except (DobotConnectionError, DobotTimeout) as e:
        raise UsageError(f"cannot reach the controller: {e}")
    if args.json:
        _print_json(result)
    if not args.arm:
        return 0 if result["preflight"]["ok"] else 1
    return 0 if result["outcome"] == "completed" else 1


def cmd_import(args) -> int:
    from emboalign_viz.cli.imports import format_import, import_scene

    result = import_scene(rgb=args.rgb, depth=args.depth, intrinsics=args.intrinsics, instruction=args.instruction,
                          depth_format=args.depth_format, size=args.size, extrinsics=args.extrinsics,
                          rollouts=args.rollouts, rollout_depth=args.rollout_depth, masks=args.masks,
                          constraints=args.constraints, store=args.store, frames=args.frames, seed=args.seed,
                          quiet_progress=False, sam_prompts=args.sam, sam_checkpoint=args.sam_checkpoint,
                          backends=backend_choice_from_args(args))
    sys.stdout.write(format_import(result) + "\n")
    if args.json:
        _print_json(result)
    return 1 if result["errors"] else 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["gpu-check"]:  # its options are gpu_check.py's own (argparse would eat --help)
        from emboalign_viz.bench.gpu import main as gpu_main

        return gpu_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {"run": cmd_run, "bench": cmd_bench, "constraints": cmd_constraints, "session": cmd_session,
                "report": cmd_report, "demo": cmd_app, "open": cmd_app, "app": cmd_app,
                "robot-sim": cmd_robot_sim, "dispatch": cmd_dispatch, "import": cmd_import}
    from emboalign_viz.store.schema import SessionError

    try:
        return handlers[args.command](args)
    except SessionError as e:
        sys.stderr.write(f"emboalign-viz {args.command}: error: {e}\n")
        return 2
    except UsageError as e:
        sys.stderr.write(f"emboalign-viz {args.command}: error: {e}\n")
        return 2
    except ValueError as e:  # config validation names the field
        sys.stderr.write(f"emboalign-viz {args.command}: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
