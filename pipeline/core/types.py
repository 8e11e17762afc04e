"""Data passed between the stages of the pipeline.

Every stage is a function of these frozen dataclasses and returns one of them. Arrays are numpy;
shapes are given in each field's comment. Frames: the world frame is the robot base, z up, SI units
(metres, radians). Cameras use the OpenCV convention (x right, y down, z forward). Poses are 4x4
float64 matrices named by frame: ``T_world_cam`` maps camera coordinates into the world.

Nothing here imports a UI, a model library or the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

# ----------------------------------------------------------------------------------------------
# Stage names: defined once, used by the graph, the CLI, the UI and the session.
# ----------------------------------------------------------------------------------------------

STAGES: tuple[str, ...] = (
    "observation",
    "keypoints",
    "constraints",
    "rollouts",
    "plausibility",
    "tracking",
    "depth",  # depth and lifting
    "selection",
    "grasp",
    "retarget",
    "optimize",
    "execute",
)

STAGE_TITLES: dict[str, str] = {
    "observation": "Observation",
    "keypoints": "Keypoints",
    "constraints": "Constraints",
    "rollouts": "Rollouts",
    "plausibility": "Plausibility",
    "tracking": "Tracking",
    "depth": "Depth and lifting",
    "selection": "Selection",
    "grasp": "Grasp",
    "retarget": "Retarget",
    "optimize": "Optimize",
    "execute": "Execute",
}


@dataclass(frozen=True)
class Camera:
    """A calibrated pinhole camera."""

    K: np.ndarray  # (3, 3) float64 intrinsics, pixels
    T_world_cam: np.ndarray  # (4, 4) float64 camera-to-world
    width: int
    height: int

    def __post_init__(self) -> None:
        if np.shape(self.K) != (3, 3):
            raise ValueError(f"Camera.K should have shape (3, 3), got {np.shape(self.K)}.")
        if np.shape(self.T_world_cam) != (4, 4):
            raise ValueError(
                f"Camera.T_world_cam should have shape (4, 4), got {np.shape(self.T_world_cam)}."
            )


@dataclass(frozen=True)
class Observation:
    """The initial RGB-D observation o = (I, D) and the instruction."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres; 0 where invalid
    camera: Camera
    instruction: str
    instance_masks: np.ndarray  # (H, W) int32 instance id per pixel; 0 = background / table
    instance_names: dict[int, str]  # instance id -> object name ("green_block", ...)
    backend: str  # e.g. "embedded:sim-tabletop"
    task: str = ""  # sim task name when made by the embedded tabletop, else ""


@dataclass(frozen=True)
class Keypoints:
    """Keypoints proposed on instance masks, numbered as the VLM sees them (0-based)."""

    uv: np.ndarray  # (K, 2) float64 pixel coordinates (u = column, v = row)
    xyz: np.ndarray  # (K, 3) float64 world positions back-projected from the observation depth
    instance_ids: np.ndarray  # (K,) int32 instance id of the mask each keypoint came from
    object_names: tuple[str, ...]  # (K,) object name of each keypoint
    kinds: tuple[str, ...]  # (K,) "interior" | "extremum"
    annotated_rgb: np.ndarray  # (H, W, 3) uint8 the image with numbered labels, as the VLM sees it
    crowded: tuple[tuple[int, int], ...]  # pairs of keypoints whose labels overlap or nearly do
    backend: str
    version: int = 1  # bumped by every edit

    @property
    def count(self) -> int:
        """K, the number of keypoints."""
        return int(self.uv.shape[0])


@dataclass(frozen=True)
class ConstraintSpec:
    """One constraint function of a program, as parsed (not yet evaluated)."""

    name: str
    doc: str
    scope: str  # "goal" | "path" | "uniform"
    stage: int  # 1-based stage index
    enabled: bool = True
    error: str | None = None  # compile error belonging to this constraint, if any
    lineno: int = 0  # first line of the def in the program source


@dataclass(frozen=True)
class ConstraintProgram:
    """A versioned constraint program (VLM-written or edited in the browser)."""

    source: str  # Python source holding `def name(end_effector, keypoints) -> float` functions
    constraints: tuple[ConstraintSpec, ...]
    num_stages: int
    stage_bounds: tuple[float, ...]  # (num_stages + 1,) fractions of the trajectory in [0, 1]
    grasp_keypoint: int | None  # keypoint index whose track stands in for end_effector in a video
    grasp_keypoints: tuple[int, ...]  # ReKep per-stage grasp keypoints (-1 = none)
    release_keypoints: tuple[int, ...]  # ReKep per-stage release keypoints (-1 = none)
    version: int
    parent_version: int | None
    origin: str  # "vlm" | "edit" | "import"
    backend: str  # who wrote it: "embedded:recorded-program", "openai:<model>", "user"
    program_error: str | None = None  # an error that belongs to no single constraint

    @property
    def names(self) -> tuple[str, ...]:
        """The constraint names, in the order of the value columns."""
        return tuple(c.name for c in self.constraints)


@dataclass(frozen=True)
class Rollout:
    """One candidate video V_i: RGB only, like a VGM's output."""

    index: int
    frames: np.ndarray  # (T, H, W, 3) uint8, exactly the decoded frames the pipeline consumes
    fps: float
    backend: str
    video_mp4: bytes = b""  # the encoded video these frames were decoded from (stored verbatim)


@dataclass(frozen=True)
class RolloutSet:
    """The N candidate rollouts of one rollouts stage run, and who made them."""

    rollouts: tuple[Rollout, ...]
    backend: str
    seed: int

    @property
    def count(self) -> int:
        """N, the number of rollouts."""
        return len(self.rollouts)


@dataclass(frozen=True)
class Plausibility:
    """s_vis of Eq. 3 for every rollout; lower is more plausible."""

    s_vis: np.ndarray  # (N,) float64
    per_anchor: np.ndarray  # (N, S) float64 cosine discrepancy at each anchor s
    anchors: np.ndarray  # (S,) int frame index of each anchor (last context frame)
    context: int  # C
    predict: int  # M
    backend: str  # "embedded:latent-world-model@<sha256[:12]>" or "vjepa2:<checkpoint>"


@dataclass(frozen=True)
class Track2D:
    """2D keypoint tracks in one rollout."""

    rollout: int
    uv: np.ndarray  # (T, K, 2) float64
    visible: np.ndarray  # (T, K) bool
    fb_error: np.ndarray  # (T, K) float64 forward-backward error, pixels (0 at frame 0)
    backend: str
    # A tracker's support points, when it tracks some (None otherwise, and in older sessions):
    support_uv: np.ndarray | None = None  # (T, S, 2) float32 pixels
    support_visible: np.ndarray | None = None  # (T, S) bool: seen and moving with its object
    support_instance: np.ndarray | None = None  # (S,) int32 instance id of each support point
    # The tracker's rigid motion of each support instance (sorted ids of support_instance, 0 left
    # out), in the camera frame from frame 0, where it fitted one (nan elsewhere):
    support_motion: np.ndarray | None = None  # (T, M, 4, 4) float32


@dataclass(frozen=True)
class DepthFit:
    """Affine calibration alpha * D_hat_1 + beta ~ D on valid pixels."""

    alpha: float
    beta: float
    residual_rmse: float  # metres, over the pixels used in the fit
    inlier_fraction: float
    residual_map: np.ndarray  # (H, W) float32 |alpha*D_hat_1+beta - D| metres; nan where not used
    space: str  # "depth" or "inverse-depth"


@dataclass(frozen=True)
class Track3D:
    """Lifted 3D keypoint trajectory K_i of one rollout."""

    rollout: int
    xyz: np.ndarray  # (T, K, 3) float64 world coordinates
    valid: np.ndarray  # (T, K) bool (visible and with valid depth)
    depth_fit: DepthFit
    backend: str  # depth backend
    fill: np.ndarray | None = None  # (T, K) int8: 0 seen, 1 occluded (follows its object), 2 vanished, 3 held


@dataclass(frozen=True)
class Diagnostics:
    """Beyond the paper: computed for every rollout, shown, not used for selection unless enabled."""

    rollout: int
    first_frame_error: float  # mean absolute RGB difference (0..1) between frame 0 and the observation
    camera_motion_px: np.ndarray  # (T,) estimated background displacement relative to frame 0, pixels
    camera_motion_max_px: float


@dataclass(frozen=True)
class Violation:
    """Where one constraint is violated in one keypoint trajectory."""

    constraint: str
    timesteps: tuple[int, ...]  # timesteps in scope with value > 0
    max_value: float
    cost: float  # sum of squared hinges in scope


@dataclass(frozen=True)
class RolloutCost:
    """The spatial cost of Eq. 2 / 4 of one lifted rollout, broken down."""

    rollout: int
    total: float
    per_constraint: dict[str, float]
    values: np.ndarray  # (T, C) raw constraint values (<= 0 satisfied); nan where it errored
    violations: tuple[Violation, ...]
    errors: dict[str, str]  # constraint name -> evaluation error


@dataclass(frozen=True)
class Decision:
    """Selection's verdict on one rollout, with the reason in words and numbers."""

    rollout: int
    rank: int  # 0 = most plausible
    s_vis: float
    lifted: bool
    cost: float | None  # None if never lifted
    status: str  # "accepted" | "rejected" | "not-lifted" | "fallback"
    reason: str  # words and numbers


@dataclass(frozen=True)
class Selection:
    """Eq. 5 over every rollout: the accepted one (None: none) and each decision."""

    accepted: int | None
    decisions: tuple[Decision, ...]  # one per rollout, in s_vis rank order
    eps: float
    order: tuple[int, ...]  # rollout indices by ascending s_vis
    lifted_order: tuple[int, ...]  # the rollouts that were lifted, in the order they were lifted
    fallback: str  # "none" | "min-cost"
    use_diagnostics: bool


@dataclass(frozen=True)
class Grasp:
    """The gripper pose at grasp time; fixes the gripper-object transform."""

    T_world_grasp: np.ndarray  # (4, 4) gripper (TCP) pose in the world; x closing, z approach
    width: float  # metres between the contacts
    quality: float  # 0..1
    object_name: str
    contacts: np.ndarray  # (2, 3) world contact points
    candidates: int  # how many antipodal pairs were found
    backend: str


@dataclass(frozen=True)
class Trajectory:
    """An end-effector trajectory xi_{1:T}."""

    T_world_ee: np.ndarray  # (T, 4, 4) gripper poses
    T_world_obj: np.ndarray  # (T, 4, 4) object motion relative to frame 0 (identity at t = 0)
    fit_residual: np.ndarray  # (T,) rigid-fit RMS residual, metres (0 when not retargeted)
    source: str  # "retarget:<rollout>" | "optimized" | "heuristic"


@dataclass(frozen=True)
class OptTrace:
    """Every iterate of the Eq. 6 solver."""

    iterates: np.ndarray  # (I, T, 6) xi_t = (p_t, r_t) per iterate; row 0 is xi0
    objective: np.ndarray  # (I,)
    constraint_costs: np.ndarray  # (I, C) cost of each constraint at each iterate
    fidelity: np.ndarray  # (I,)
    constraint_names: tuple[str, ...]
    message: str
    success: bool
    nit: int
    nfev: int
    njev: int
    duration_s: float
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Verdict:
    """Whether a trial succeeded, and who said so."""

    success: bool
    source: str  # "kinematic-sim" | "simulated-controller" | "real-robot" | "human"
    details: dict[str, Any]  # measured numbers against their thresholds
    reason: str


# ----------------------------------------------------------------------------------------------
# Stage outputs that bundle several results (what the stage graph stores per stage).
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scores:
    """Output of the plausibility stage: s_vis plus the two diagnostics for every rollout."""

    plausibility: Plausibility
    diagnostics: tuple[Diagnostics, ...]  # one per rollout, by rollout index


@dataclass(frozen=True)
class Tracks:
    """Output of the tracking stage: the rollouts tracked so far (on demand, in selection order)."""

    tracks: tuple[Track2D, ...]

    def get(self, rollout: int) -> Track2D | None:
        """The 2D tracks of `rollout`, None if it was not tracked."""
        for t in self.tracks:
            if t.rollout == rollout:
                return t
        return None


@dataclass(frozen=True)
class Lifted:
    """Output of the depth-and-lifting stage: the rollouts lifted to 3D so far."""

    tracks: tuple[Track3D, ...]

    def get(self, rollout: int) -> Track3D | None:
        """The lifted tracks of `rollout`, None if it was not lifted."""
        for t in self.tracks:
            if t.rollout == rollout:
                return t
        return None


@dataclass(frozen=True)
class SelectionResult:
    """The selection stage's output: the selection and the spatial cost of each lifted rollout."""

    selection: Selection
    costs: tuple[RolloutCost, ...]  # one per lifted rollout

    def cost(self, rollout: int) -> RolloutCost | None:
        """The spatial cost of `rollout`, None if it was not lifted."""
        for c in self.costs:
            if c.rollout == rollout:
                return c
        return None


@dataclass(frozen=True)
class OptimizeResult:
    """The optimize stage's output: the optimized trajectory and every iterate."""

    trajectory: Trajectory
    trace: OptTrace


@dataclass(frozen=True)
class Execution:
    """Output of the execute stage."""

    verdict: Verdict
    trajectory_source: str  # which trajectory was executed ("optimized", "retarget:3", ...)
    record: dict[str, Any]  # executor's log (object poses per step, contact events), JSON-able + arrays
