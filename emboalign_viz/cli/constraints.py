"""`emboalign-viz constraints check | export-rekep`: constraint programs on their own."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from emboalign_viz.cli.common import UsageError, print_json
from emboalign_viz.runner import export_program_rekep
from pipeline.constraints import check_program


def cmd_constraints(args) -> int:
    """Write a program as a ReKep folder, or compile it and evaluate every constraint once (exit 1 if not ok)."""
    if args.constraints == "export-rekep":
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
    report = check_program(args.program, None if keypoints is None else np.asarray(keypoints),
                           None if ee is None else np.asarray(ee))
    if args.json:
        print_json(report.to_dict())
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
