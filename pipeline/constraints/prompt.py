"""What the VLM is asked and what is taken from its answer: the constraints prompt, the program extraction.

`build_prompt` writes the text sent with the keypoint-annotated image, in the style of ReKep and the
paper (Sec. III-A): constraints are Python functions over the numbered keypoints, grouped in stages,
with sub-goal (goal) and path scopes, written with only what the sandbox allows (listed from
`sandbox/whitelist.py`). `extract_program` takes the program out of the answer's ```python block.
Both are plain text functions, independent of the server (see `openai.py` for the client).
"""

from __future__ import annotations

import re

import numpy as np

import pipeline.constraints.sandbox.whitelist as W
from pipeline.core.types import Keypoints, Observation

# A made-up scene shown in the prompt as an example of the format.
EXAMPLE_PROGRAM = '''# Stage 1: grasp the mug by its handle (keypoint 4).
# Stage 2: carry the mug upright until it is above the plate (keypoints 7, 8), then release it.
def stage1_subgoal_constraint1(end_effector, keypoints):
    """The gripper is at the mug's handle."""
    return np.linalg.norm(end_effector - keypoints[4]) - 0.01


def stage2_subgoal_constraint1(end_effector, keypoints):
    """The mug's bottom (keypoint 2) is 2 cm above the plate's centre."""
    plate = (keypoints[7] + keypoints[8]) / 2.0
    return np.linalg.norm(keypoints[2] - (plate + np.array([0.0, 0.0, 0.02]))) - 0.015


def stage2_path_constraint1(end_effector, keypoints):
    """The mug stays upright: its rim (keypoint 5) stays above its bottom (keypoint 2)."""
    axis = keypoints[5] - keypoints[2]
    return np.linalg.norm(axis[:2]) - 0.3 * np.linalg.norm(axis)


def stage2_path_constraint2(end_effector, keypoints):
    """The mug stays in the gripper."""
    return get_grasping_cost_by_keypoint_idx(4)


num_stages = 2
grasp_keypoints = [4, -1]
release_keypoints = [-1, 4]'''


def _wrap(names: list[str], width: int = 96, indent: str = "  ") -> str:
    lines, line = [], indent
    for n in names:
        if len(line) + len(n) + 1 > width and line.strip():
            lines.append(line.rstrip())
            line = indent
        line += n + " "
    lines.append(line.rstrip())
    return "\n".join(lines)


def is_camera_framed(observation: Observation) -> bool:
    """Whether positions are in the camera frame: an imported scene without extrinsics (identity pose)."""
    return bool(np.allclose(np.asarray(observation.camera.T_world_cam, dtype=np.float64), np.eye(4)))


def build_prompt(instruction: str, keypoints: Keypoints, *, camera_framed: bool = False,
                 include_positions: bool = True) -> str:
    """The text sent with the annotated keypoint image (ReKep / EmboAlign style).

    Args:
        instruction: The task in words.
        keypoints: The proposed keypoints; their indices are the labels in the image.
        camera_framed: Positions are in the camera frame (a scene imported without extrinsics).
        include_positions: List each keypoint's object and 3D position (metres) under the image.
    """
    K = keypoints.count
    if camera_framed:
        frame = ("Positions are in metres in the camera frame (OpenCV convention: x to the right in the image, "
                 "y down in the image, z forward along the viewing direction); there is no robot base frame.")
    else:
        frame = "Positions are in metres in the robot base frame: x and y span the table, z points up."
    parts = [
        "You write the constraints of a robot manipulation task as Python code.",
        "",
        "## The scene",
        "The image is the robot camera's view of the scene. Numbered keypoints are drawn on the task-relevant "
        "objects: each is a white box with a red number, centred on the point it marks. The numbers are "
        f"0-based indices into the `keypoints` array; there are {K} keypoints (0 to {K - 1}). {frame}",
    ]
    if include_positions and K:
        parts += ["", "The keypoints (index: object, kind, position x y z in metres):"]
        for i in range(K):
            x, y, z = (float(v) for v in np.asarray(keypoints.xyz[i], dtype=np.float64))
            obj = keypoints.object_names[i] if i < len(keypoints.object_names) else "?"
            kind = keypoints.kinds[i] if i < len(keypoints.kinds) else "?"
            parts.append(f"  {i}: {obj}, {kind}, ({x:+.3f}, {y:+.3f}, {z:+.3f})")
    parts += [
        "",
        "## The task",
        f'Instruction: "{instruction.strip()}"',
        "",
        "## What to write",
        "A set of constraints that any motion accomplishing the task must satisfy. The same constraints are "
        "used to choose the best of several generated videos of the task and to optimise the robot's "
        "trajectory, so they must describe the task itself (where objects must end up, how they may move "
        "on the way), not one particular video.",
        "",
        "Each constraint is a module-level Python function named",
        "  `def stage{N}_subgoal_constraint{M}(end_effector, keypoints):`  or",
        "  `def stage{N}_path_constraint{M}(end_effector, keypoints):`",
        "where N is the stage and M numbers the constraints of that stage and kind, both from 1.",
        "- `end_effector` is a numpy array of shape (3,): the gripper position in metres.",
        "- `keypoints` is a numpy array of shape (K, 3): the current 3D position of every numbered keypoint; "
        "`keypoints[i]` is keypoint i in the image.",
        "- The first line of the body is a one-line docstring saying what the constraint checks (the user "
        "reads it).",
        "- It returns one float cost: <= 0 when the constraint is satisfied, > 0 when it is violated, growing "
        "with the violation. Write costs as a distance in metres minus a tolerance, e.g. "
        "`return np.linalg.norm(keypoints[3] - keypoints[7]) - 0.02`.",
        "",
        "Stages: split the task at the moments the gripper grasps or releases an object (for example 1: grasp "
        "the mug, 2: carry it over the plate and let go). A task that is one motion of one grasped object "
        "may use a single stage.",
        "- A sub-goal constraint must hold at the end of its stage.",
        "- A path constraint must hold at every moment of its stage (keep the mug upright while carrying it, "
        "stay clear of an obstacle, keep holding the object).",
        "- A grasp stage has a sub-goal constraint that brings the end effector to the grasp keypoint, "
        "e.g. `return np.linalg.norm(end_effector - keypoints[4]) - 0.01`, and no path constraints.",
        "",
        "After the functions, define these at module level:",
        "  num_stages = <number of stages>",
        "  grasp_keypoints = [...]    # one entry per stage: the keypoint grasped in that stage, or -1",
        "  release_keypoints = [...]  # one entry per stage: the keypoint released at its end, or -1",
        "The keypoints of the grasped object move with the gripper; all others stay where they are unless "
        "the grasped object pushes them. In a generated video there is no robot to see: the grasped "
        "keypoint's position stands in for `end_effector`.",
        "",
        "## What the code may use",
        "Plain Python and only these numpy names, always written `np.<name>`:",
        _wrap(sorted(W.NUMPY_FUNCTIONS)),
        f"  np.linalg.{{{', '.join(sorted(W.NUMPY_LINALG))}}} and the constants "
        + ", ".join(f"np.{c}" for c in sorted(W.NUMPY_CONSTANTS)),
        "Builtins: " + ", ".join(sorted(W.SAFE_BUILTINS)) + ".",
        f"`{W.GRASP_HELPER}(i)` returns 0 when keypoint i is on the object in the gripper and 1 otherwise "
        f"(a path constraint \"keep holding the mug\" is `return {W.GRASP_HELPER}(4)`).",
        "Helper functions (module-level defs with other parameters) are allowed and may call each other.",
        "Not allowed (the program is rejected): import, lambda, class, try/except, with, raise, yield, "
        "global, del, f-strings, dict and set literals, nested defs, print, file or network access, and "
        "names or attributes starting with an underscore.",
        "",
        "## Example of the format (made-up scene: a mug and a plate; the indices are not this scene's)",
        "```python",
        EXAMPLE_PROGRAM,
        "```",
        "",
        "## Your answer",
        "Think briefly about the stages and which keypoints each constraint needs, then give the whole "
        "program in exactly one ```python code block.",
    ]
    return "\n".join(parts)


_FENCE = re.compile(r"^[ \t]*```[ \t]*([A-Za-z0-9_+.-]*)[^\n]*\n(.*?)^[ \t]*```[ \t]*$", re.DOTALL | re.MULTILINE)
_OPEN_FENCE = re.compile(r"^[ \t]*```[ \t]*(python3?|py)?[ \t]*\n(.*)\Z", re.DOTALL | re.MULTILINE | re.IGNORECASE)
_PYTHON = {"python", "python3", "py"}


def extract_program(text: str) -> tuple[str | None, list[str]]:
    """The program in an answer: its ```python blocks joined (unlabelled blocks when none is labelled).

    Prose around the blocks is ignored. An answer cut off inside a block (a token limit) gives the
    code up to the cut, with a note.

    Returns:
        (source or None when the answer has no code block, notes about what was taken).
    """
    blocks = [(m.group(1).lower(), m.group(2)) for m in _FENCE.finditer(text)]
    python = [b for lang, b in blocks if lang in _PYTHON]
    plain = [b for lang, b in blocks if lang == ""]
    notes: list[str] = []
    chosen = python or plain
    if chosen:
        if len(chosen) > 1:
            notes.append(f"the answer has {len(chosen)} code blocks; they were joined in order")
        return "\n\n".join(b.rstrip() + "\n" for b in chosen), notes
    last = None
    for m in _OPEN_FENCE.finditer(text):
        last = m
    if last is not None and "```" not in last.group(2):
        notes.append("the answer ends inside an unterminated code block (cut off?); the code up to the end was taken")
        return last.group(2).rstrip() + "\n", notes
    return None, notes
