"""`emboalign-viz`: the argument tree, and which command module runs each command.

Every command is a thin layer over functions that the tests call directly; each command group has
its module here (`run`, `app`, `bench`, `constraints`, `report`, `robot`, `imports`, `gpu`, `session`, `world_model`).
`app` and `robot` are imported when their command runs, so `--help` and the other commands do not
load viser or open3d.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from emboalign_viz.cli.bench import add_dispatch_parser, cmd_bench
from emboalign_viz.cli.common import UsageError
from emboalign_viz.cli.constraints import cmd_constraints
from emboalign_viz.cli.gpu import cmd_gpu_check
from emboalign_viz.cli.imports import cmd_import
from emboalign_viz.cli.report import cmd_report
from emboalign_viz.cli.run import cmd_run
from emboalign_viz.cli.session import cmd_session
from emboalign_viz.cli.world_model import cmd_world_model
from emboalign_viz.store import SessionError
from pipeline.core.config import FALLBACKS, SCOPE_MODES, TASKS


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default=None, help=f"one of: {', '.join(TASKS)} (default stack)")
    p.add_argument("--seed", type=int, default=None, help="the scene's seed (default 0)")
    p.add_argument("--session", type=Path, default=None, metavar="DIR",
                   help="continue this stored session (imported or embedded) from its first stale or pending "
                        "stage instead of making a new one")
    p.add_argument("--grasp-keypoint", type=int, default=None, metavar="I",
                   help="with --session: the keypoint the gripper grasps (a new program version)")
    p.add_argument("--robot-sim", action="store_true",
                   help="with --session on an imported scene: execute also streams the plan to a simulated "
                        "Nova 2 controller (else the execute stage is plan + pre-flight only)")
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
    """--plausibility / --tracker / --depth / --video / --vlm / --grasp / --device (pipeline/graph/backends.py)."""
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


def _add_setup_options(p: argparse.ArgumentParser) -> None:
    """The Scene setup tab's options of `demo`, `open` and `app` (docs/import.md, "Scene setup")."""
    p.add_argument("--data-root", action="append", default=[], metavar="DIR",
                   help="a folder the page may load videos, depth and ReKep folders from, besides the session "
                        "store (repeatable)")
    p.add_argument("--sam-checkpoint", default=None, metavar="CKPT",
                   help="SAM / SAM2 weights for the masks (else $EMBOALIGN_SAM_CHECKPOINT, else OpenCV GrabCut)")


def build_parser() -> argparse.ArgumentParser:
    """Every command, subcommand and flag of `emboalign-viz`."""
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
    p.add_argument("--example", default=None, metavar="MODE",
                   help="start one of the failure-mode examples instead (e.g. retargeting-failure; docs/tasks.md)")
    _add_setup_options(p)
    p = sub.add_parser("open", help="serve a stored session in the browser")
    p.add_argument("session_dir", type=Path)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--rollout", type=int, default=None, help="select this rollout on load")
    p.add_argument("--frame", type=int, default=None, help="show this frame on load")
    _add_setup_options(p)
    p = sub.add_parser("app", help="the browser app with a session picker")
    p.add_argument("--store", type=Path, default=None)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    _add_setup_options(p)

    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="bench", required=True)
    b = bsub.add_parser("tasks", help="the component ablation over the six tasks + selection statistics")
    g = b.add_mutually_exclusive_group()
    g.add_argument("--trials", type=int, default=None, help="trials per task: seeds 0..K-1 (default 3)")
    g.add_argument("--seeds", default=None, help="seeds per task: a range A-B or a list A,B,C")
    b.add_argument("--tasks", default=",".join(TASKS), help="all or a comma-separated subset of tasks")
    b.add_argument("--n", type=int, default=None, help="rollouts per trial (default 16)")
    b.add_argument("--frames", type=int, default=None, help="frames per rollout (default 48)")
    b.add_argument("--store", type=Path, default=None)
    b.add_argument("--markdown", action="store_true", help="also print the ablation as a Markdown table")
    b.add_argument("--json", action="store_true")
    b = bsub.add_parser("tracking", help="2D tracking and 3D lifting errors against the embedded world's truth")
    b.add_argument("--tasks", default="all", help="all or a comma-separated subset of tasks")
    b.add_argument("--seeds", default="100", help="seeds per task: a range A-B or a list A,B,C (default 100)")
    b.add_argument("--n", type=int, default=None, help="rollouts per trial (default 16)")
    b.add_argument("--frames", type=int, default=None, help="frames per rollout (default 48)")
    b.add_argument("--json", action="store_true", help="every figure as one JSON object instead of the table")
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

    b = bsub.add_parser("triage", help="failure triage against one known injected cause per trial")
    b.add_argument("--tasks", default="all")
    b.add_argument("--seeds", default="200-209", help="evaluation seeds to take base trials from (A-B or a list)")
    b.add_argument("--bases", type=int, default=14, help="base trials (each gives 5 trials: 4 causes + a clean one)")
    b.add_argument("--json", action="store_true")
    b = bsub.add_parser("review", help="explain / badge / triage timings against their targets")
    b.add_argument("--json", action="store_true")
    add_dispatch_parser(bsub)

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

    p = sub.add_parser("explain", help="what would change each rollout's decision, from the stored costs")
    p.add_argument("session", help="a session directory or id; DIR@N takes selection version N of it")
    p.add_argument("--rollout", type=int, default=None, help="only this rollout")
    p.add_argument("--store", type=Path, default=None)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("triage", help="suggest a failure mode (machine suggestion, with evidence) for failed trials")
    p.add_argument("target", help="a session directory, or a store directory (every session in it)")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("diff", help="what changed between two sessions, or two selection versions of one (DIR@N)")
    p.add_argument("a", help="a session directory or id; DIR@N takes selection version N of it")
    p.add_argument("b")
    p.add_argument("--all", action="store_true", help="every rollout, not only those whose decision or cost changed")
    p.add_argument("--store", type=Path, default=None)
    p.add_argument("--json", action="store_true")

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
    p.add_argument("--robot-config", type=Path, default=None, metavar="FILE",
                   help="robot config (.toml or .json): tool, base and joint limits (docs/robot.md)")
    p.add_argument("--tool-offset", default=None, metavar="POSE",
                   help="TCP in the flange frame: x,y,z[,rx,ry,rz] (m, deg), 16 numbers of a 4x4, or a file "
                        "(default 0,0,0.166: the tabletop gripper)")
    p.add_argument("--T-world-base", dest="T_world_base", default=None, metavar="POSE",
                   help="robot base in the session's world: a 4x4 file or values as --tool-offset (default identity)")
    p.add_argument("--T-base-cam", dest="T_base_cam", type=Path, default=None, metavar="FILE",
                   help="camera-framed session only: the camera in the robot base (calibrate's T_base_cam.txt)")
    p.add_argument("--json", action="store_true", help="end with one JSON object on the last stdout line")

    p = sub.add_parser("calibrate", help="camera-to-robot hand-eye calibration from ChArUco images and flange poses")
    p.add_argument("--images", type=Path, default=None, metavar="DIR", help="folder of board images")
    p.add_argument("--poses", type=Path, default=None, metavar="FILE",
                   help="poses JSON, the flange pose per image (default DIR/poses.json; docs/robot.md)")
    p.add_argument("--board", required=True, metavar="SPEC",
                   help="ChArUco board in metres, e.g. squares_x=7,squares_y=5,square=0.03,marker=0.022,"
                        "dict=DICT_5X5_100 (legacy=1: a board from OpenCV < 4.6)")
    p.add_argument("--intrinsics", type=Path, default=None, metavar="K", help="3x3 K as text or JSON (as import reads)")
    p.add_argument("--dist", default=None, help="distortion k1,k2,p1,p2[,k3] (default none: rectified images)")
    p.add_argument("--mode", choices=("eye-to-hand", "eye-in-hand"), default="eye-to-hand",
                   help="eye-to-hand: camera fixed, board on the flange (default); eye-in-hand: camera on the flange")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder (default DIR/calibration)")
    p.add_argument("--scene-pose", default=None, metavar="POSE",
                   help="eye-in-hand: flange pose x,y,z mm, rx,ry,rz deg of the scene image, to write its T_base_cam")
    p.add_argument("--min-corners", type=int, default=None, help="drop views with fewer ChArUco corners (default 6)")
    p.add_argument("--max-reproj-px", type=float, default=None, help="drop views with a higher PnP RMS (default 1)")
    p.add_argument("--max-residual-mm", type=float, default=None,
                   help="drop views inconsistent with the others by more than this AX=XB residual (default 5)")
    p.add_argument("--max-residual-deg", type=float, default=None, help="... or by this many degrees (default 0.5)")
    p.add_argument("--method", default="park", choices=("tsai", "park", "horaud", "andreff", "daniilidis"),
                   help="cv2.calibrateHandEye method (then refined on every corner's reprojection error)")
    p.add_argument("--no-refine", action="store_true", help="keep OpenCV's closed form, skip the joint refinement")
    p.add_argument("--board-image", type=Path, default=None, metavar="PNG", help="write the board to print")
    p.add_argument("--board-dpi", type=int, default=300, help="printer resolution for --board-image")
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
                   help="folder of per-rollout depth (a folder of per-frame .npy/.npz/.png or one (T,H,W) "
                        ".npy/.npz each)")
    p.add_argument("--frames", type=int, default=None, help="frames per rollout T after resampling (default 48)")
    p.add_argument("--masks", type=Path, nargs="+", action="extend", default=[],
                   help="instance masks: label PNGs (integer ids) or one binary PNG per object (name = stem)")
    p.add_argument("--constraints", type=Path, default=None, help="a constraint program (.py) or ReKep folder")
    p.add_argument("--vlm-answer", type=Path, default=None, metavar="FILE",
                   help="a VLM's full reply (text, code fenced or not): the constraints stage (import:vlm-answer)")
    p.add_argument("--scores", type=Path, default=None, metavar="FILE",
                   help="s_vis per rollout video (JSON list or {stem: score}, .npy, CSV): plausibility (import:scores)")
    p.add_argument("--tracks2d", type=Path, default=None, metavar="FILE",
                   help="2D tracks (N,T,K,2) + visibility (N,T,K) .npz, or a folder of per-rollout "
                        "files: tracking (import:tracks2d)")
    p.add_argument("--tracks3d", type=Path, default=None, metavar="FILE",
                   help="world-frame 3D keypoint tracks (N,T,K,3) [+ valid] .npz/.npy: depth and lifting "
                        "(import:tracks3d; wins over --rollout-depth)")
    p.add_argument("--sam", type=Path, default=None, metavar="PROMPTS.json",
                   help='masks from SAM / SAM2 prompted by [{"name", "box" | "points"}] (instead of --masks)')
    p.add_argument("--sam-checkpoint", default=None, help="SAM / SAM2 weights: local folder or HF cache id")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--store", type=Path, default=None)
    p.add_argument("--json", action="store_true", help="end with one JSON object on the last stdout line")
    add_backend_options(p, depth_flag="--depth-backend")  # --depth is the observation's depth file here

    p = sub.add_parser("gpu-check", help="run each real model backend on a GPU and print throughput "
                                         "(skips cleanly without a GPU)", add_help=False)
    p.add_argument("gpu_args", nargs=argparse.REMAINDER, help="options of emboalign_viz/bench/gpu.py (--help)")

    p = sub.add_parser("world-model", help="the embedded plausibility backend's latent world model")
    wsub = p.add_subparsers(dest="world_model", required=True)
    w = wsub.add_parser("train", help="train it self-supervised on clean rollouts of training seeds (>= 10000)")
    w.add_argument("--seeds", default=None, help="training world seeds per task, A-B or a list (default 10000-10007)")
    w.add_argument("--out", type=Path, default=None, help="weights file to write (default: the shipped weights)")
    w.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the shipped weights')")
    w.add_argument("--json", action="store_true")

    p = sub.add_parser("session", help="sessions on disk")
    ssub = p.add_subparsers(dest="session", required=True)
    s = ssub.add_parser("validate", help="check a session directory against the schema")
    s.add_argument("dir", type=Path)
    s = ssub.add_parser("list", help="list the sessions in a store")
    s.add_argument("--store", type=Path, default=None)
    return parser


def _cmd_app(args) -> int:
    from emboalign_viz.cli.app import cmd_app  # heavy: viser loads only for demo / open / app

    return cmd_app(args)


def _cmd_review(args) -> int:
    from emboalign_viz.cli import review  # reads stored sessions only

    return {"explain": review.cmd_explain, "triage": review.cmd_triage,
            "diff": review.cmd_diff}[args.command](args)


def _cmd_robot(args) -> int:
    from emboalign_viz.cli import robot  # heavy: the robot stack loads open3d (through pipeline.sim)

    return robot.cmd_robot_sim(args) if args.command == "robot-sim" else robot.cmd_dispatch(args)


def _cmd_calibrate(args) -> int:
    from emboalign_viz.cli.calibrate import cmd_calibrate  # heavy: OpenCV's aruco and the robot model

    return cmd_calibrate(args)


HANDLERS = {"run": cmd_run, "bench": cmd_bench, "constraints": cmd_constraints, "session": cmd_session,
            "report": cmd_report, "demo": _cmd_app, "open": _cmd_app, "app": _cmd_app,
            "robot-sim": _cmd_robot, "dispatch": _cmd_robot, "calibrate": _cmd_calibrate, "import": cmd_import, "world-model": cmd_world_model,
            "explain": _cmd_review, "triage": _cmd_review,
            "diff": _cmd_review}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["gpu-check"]:  # its options are bench/gpu.py's own (argparse would eat --help)
        return cmd_gpu_check(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return HANDLERS[args.command](args)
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
