"""What each stage needs before it can run, in words: the "needs input" state and the scene setup list.

A stage that lacks an input it cannot make itself (an imported scene without masks, without a
constraint program, without rollout videos or their depth, without a camera-to-base calibration) is
not run: the graph records it as "needs-input" with the sentence `missing_input` gives, which says what
is missing and what to do. `requirements` lists the same facts for every stage, present or not, for
the app's scene setup panel.

Only the trial's own state is read (its outputs, backends, world and calibration flag); nothing here
runs a stage.
"""

from __future__ import annotations

from dataclasses import dataclass

# The actions of the scene setup that add each input (the panel keys its widgets by these).
ACTIONS: tuple[str, ...] = ("masks", "keypoints", "program", "rollouts", "rollout_depth", "extrinsics",
                            "grasp_keypoint")


@dataclass(frozen=True)
class Requirement:
    """One input of one stage: whether it is there, and the sentence that says what it is or what to do."""

    stage: str  # the stage that reads it
    what: str  # the input, in a few words ("object masks")
    present: bool
    detail: str  # present: what is there ("3 objects: ..."); missing: what is missing and what to do
    action: str  # one of ACTIONS: the setup action that adds it


def _masks(trial) -> Requirement:
    obs = trial.outputs.get("observation")
    names = {} if obs is None else dict(obs.instance_names)
    if names:
        return Requirement("keypoints", "object masks", True,
                           f"{len(names)} object(s): " + ", ".join(names[k] for k in sorted(names)), "masks")
    return Requirement("keypoints", "object masks", False,
                       "No object masks yet, so there is nothing to put keypoints on. Draw a box or click points "
                       "on an object in Scene setup (GrabCut, or SAM when its weights are configured), or import "
                       "with --masks.", "masks")


def _keypoints(trial) -> Requirement:
    kp = trial.outputs.get("keypoints")
    if kp is not None and kp.count > 0:
        return Requirement("constraints", "keypoints", True, f"{kp.count} keypoint(s), version {kp.version}",
                           "keypoints")
    return Requirement("constraints", "keypoints", False,
                       "No keypoints yet. Propose them from the masks in Scene setup, or place them by clicking "
                       "in the Keypoints tab.", "keypoints")


def _program(trial) -> Requirement:
    prog = trial.outputs.get("constraints")
    if prog is not None:
        return Requirement("constraints", "constraint program", True,
                           f"version {prog.version} ({prog.origin}), {len(prog.constraints)} constraint(s)", "program")
    vlm = getattr(trial.backends, "vlm", None)
    if vlm is not None:
        return Requirement("constraints", "constraint program", True, f"to be written by the VLM {vlm.name}",
                           "program")
    if trial.world is not None:
        return Requirement("constraints", "constraint program", True,
                           "to be written by the embedded tabletop's recorded VLM", "program")
    return Requirement("constraints", "constraint program", False,
                       "No constraint program. Write one in the Constraints editor (Scene setup starts it from a "
                       "template of the keypoints), load a ReKep folder, call a VLM, or import with --constraints.",
                       "program")


def _rollouts(trial) -> Requirement:
    video = getattr(trial.backends, "video", None)
    rs = trial.outputs.get("rollouts")
    if rs is not None and rs.count > 0:
        return Requirement("rollouts", "rollout videos", True, f"{rs.count} rollout(s) from {rs.backend}", "rollouts")
    if video is not None:
        return Requirement("rollouts", "rollout videos", True, f"from {video.name}", "rollouts")
    if trial.world is not None:
        return Requirement("rollouts", "rollout videos", True, "the embedded tabletop's video model", "rollouts")
    return Requirement("rollouts", "rollout videos", False,
                       "No rollout videos. Load a folder of videos in Scene setup, give an external video command, "
                       "or import with --rollouts DIR.", "rollouts")


def _rollout_depth(trial) -> Requirement:
    depth = trial.backends.depth
    name = getattr(depth, "name", "")
    if trial.world is not None or not name.startswith("embedded"):
        return Requirement("depth", "rollout depth", True, f"from {name}", "rollout_depth")
    return Requirement("depth", "rollout depth", False,
                       "No depth for the rollout videos (the embedded depth backend needs the simulated tabletop). "
                       "Load a folder of depth files in Scene setup, choose a depth backend (depth-anything, "
                       "command:...), or import with --rollout-depth DIR.", "rollout_depth")


def _grasp_keypoint(trial) -> Requirement:
    prog = trial.outputs.get("constraints")
    if prog is None:
        return Requirement("grasp", "grasp keypoint", False,
                           "The grasp keypoint is named by the constraint program (grasp_keypoint = i); there is no "
                           "program yet.", "grasp_keypoint")
    g = prog.grasp_keypoint
    kp = trial.outputs.get("keypoints")
    if g is None:
        return Requirement("grasp", "grasp keypoint", False,
                           "The program names no grasp keypoint. Add `grasp_keypoint = i` to it, mark one in Scene "
                           "setup, or run with --grasp-keypoint I.", "grasp_keypoint")
    if kp is not None and not 0 <= g < kp.count:
        return Requirement("grasp", "grasp keypoint", False,
                           f"The program's grasp keypoint {g} is not one of the {kp.count} keypoints (0..{kp.count - 1})."
                           " Mark another in Scene setup or run with --grasp-keypoint I.", "grasp_keypoint")
    obj = kp.object_names[g] if kp is not None else "?"
    return Requirement("grasp", "grasp keypoint", True, f"keypoint {g} on {obj}", "grasp_keypoint")


CALIBRATION_HELP = ("The camera-to-base calibration is missing (the scene was imported without --extrinsics), so "
                    "the trajectory cannot be placed in the robot's frame. Calibrate the camera to the robot base "
                    "(hand-eye calibration with a ChArUco board), save the 4x4 T_base_cam as text or JSON, and "
                    "import the scene again with --extrinsics FILE. Every stage before execute still runs.")


def _extrinsics(trial) -> Requirement:
    if trial.world is not None:
        return Requirement("execute", "camera-to-base calibration", True, "the embedded tabletop (exact)", "extrinsics")
    if getattr(trial, "camera_framed", False):
        return Requirement("execute", "camera-to-base calibration", False, CALIBRATION_HELP, "extrinsics")
    return Requirement("execute", "camera-to-base calibration", True, "T_world_cam from the import", "extrinsics")


def requirements(trial) -> list[Requirement]:
    """Every input of every stage that can lack one, in stage order (present ones included)."""
    return [_masks(trial), _keypoints(trial), _program(trial), _rollouts(trial), _rollout_depth(trial),
            _grasp_keypoint(trial), _extrinsics(trial)]


_CHECKS = {
    "keypoints": (_masks,),
    "constraints": (_keypoints, _program),
    "rollouts": (_rollouts,),
    "tracking": (_keypoints,),
    "depth": (_rollout_depth,),
    "grasp": (_grasp_keypoint,),
    "execute": (_extrinsics,),
}


def missing_input(trial, stage: str) -> str | None:
    """The sentence saying what `stage` lacks and what to do; None when it has every input it needs.

    Upstream stages are not judged here: a stage whose upstream is not done is skipped by the graph.
    """
    for check in _CHECKS.get(stage, ()):
        req = check(trial)
        if not req.present:
            return req.detail
    return None
