"""The simulated video generator: N scripted rollouts with labelled, injected defects.

`SimPrivate` is evaluation-only ground truth (defect labels, per-frame poses); the pipeline never
reads it except through `rendered_depth`, the embedded depth backend's source.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.core.config import TASKS
from pipeline.core.context import StageContext
from pipeline.sim._primitives import Motion
from pipeline.sim._render import FrameState, renderer_for
from pipeline.sim._script import DEFECTS, LABELS, script_rollout
from pipeline.sim._world import WorldSpec


@dataclass(frozen=True, eq=False)
class RolloutTruth:
    """Ground truth of one rollout."""

    label: str  # "clean" or a defect type
    params: dict[str, Any]  # the defect's parameters (offsets, frames, factors) and script choices
    poses: np.ndarray  # (M, T, 4, 4) object poses
    deform: np.ndarray  # (M, T, 3, 3) linear map in each object's frame (identity = rigid)
    visible: np.ndarray  # (M, T) bool
    T_world_ee: np.ndarray  # (T, 4, 4) the drawn gripper's TCP
    gripper_width: np.ndarray  # (T,) metres
    gain: np.ndarray  # (T,) global brightness

    def static_objects(self) -> np.ndarray:
        """(M,) bool: objects whose pose, deformation and visibility never change in this rollout."""
        return ((np.abs(self.poses - self.poses[:, :1]).max(axis=(1, 2, 3)) == 0)
                & (np.abs(self.deform - self.deform[:, :1]).max(axis=(1, 2, 3)) == 0)
                & (self.visible == self.visible[:, :1]).all(axis=1))

    def frame_state(self, t: int) -> FrameState:
        """What the renderer draws at frame t."""
        return FrameState(poses=self.poses[:, t], deform=self.deform[:, t], visible=self.visible[:, t],
                          T_world_ee=self.T_world_ee[t], gripper_width=float(self.gripper_width[t]),
                          gain=float(self.gain[t]))

    def to_dict(self) -> dict[str, Any]:
        """As plain JSON-able data (the session's evaluation-only folder)."""
        return {"label": self.label, "params": self.params, "poses": self.poses.tolist(),
                "deform": self.deform.tolist(), "visible": self.visible.tolist(),
                "T_world_ee": self.T_world_ee.tolist(), "gripper_width": self.gripper_width.tolist(),
                "gain": self.gain.tolist()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "RolloutTruth":
        """Inverse of `to_dict`."""
        return RolloutTruth(label=d["label"], params=d["params"], poses=np.array(d["poses"], dtype=np.float64),
                            deform=np.array(d["deform"], dtype=np.float64), visible=np.array(d["visible"], dtype=bool),
                            T_world_ee=np.array(d["T_world_ee"], dtype=np.float64),
                            gripper_width=np.array(d["gripper_width"], dtype=np.float64),
                            gain=np.array(d["gain"], dtype=np.float64))


@dataclass(frozen=True, eq=False)
class SimPrivate:
    """Evaluation-only data of a generated rollout set: stored in the session's evaluation-only folder,
    never read by the pipeline's decisions."""

    task: str
    world_seed: int
    seed: int
    n_frames: int
    object_names: tuple[str, ...]
    rollouts: tuple[RolloutTruth, ...]

    @property
    def labels(self) -> tuple[str, ...]:
        """Defect label of each rollout: "clean" or one of the defect types."""
        return tuple(r.label for r in self.rollouts)

    def to_dict(self) -> dict[str, Any]:
        """As plain JSON-able data (the session's evaluation-only folder)."""
        return {"task": self.task, "world_seed": self.world_seed, "seed": self.seed, "n_frames": self.n_frames,
                "object_names": list(self.object_names), "rollouts": [r.to_dict() for r in self.rollouts]}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "SimPrivate":
        """Inverse of `to_dict`."""
        return SimPrivate(task=d["task"], world_seed=int(d["world_seed"]), seed=int(d["seed"]),
                          n_frames=int(d["n_frames"]), object_names=tuple(d["object_names"]),
                          rollouts=tuple(RolloutTruth.from_dict(r) for r in d["rollouts"]))


def default_labels(n: int, rng: np.random.Generator) -> list[str]:
    """About half clean, the rest spread over the six defect types (each once before any repeats),
    in an order shuffled by `rng`."""
    n_clean = (n + 1) // 2
    defects: list[str] = []
    while len(defects) < n - n_clean:
        defects += list(rng.permutation(DEFECTS))
    labels = ["clean"] * n_clean + defects[: n - n_clean]
    return [str(x) for x in rng.permutation(labels)]


def _rng(world: WorldSpec, seed: int, *extra: int) -> np.random.Generator:
    return np.random.default_rng([int(world.seed) & 0xFFFFFFFF, int(seed) & 0xFFFFFFFF, TASKS.index(world.task), *extra])


def generate_rollouts(world: WorldSpec, n: int = 16, t: int = 48, seed: int = 0,
                      ctx: StageContext | None = None) -> tuple[list[np.ndarray], SimPrivate]:
    """N rollout videos of the task, like a VGM's samples, with labelled injected defects.

    Args:
        world: the scene (`make_world`).
        n: number of rollouts.
        t: frames per rollout.
        seed: rollout seed; the same (world, n, t, seed) gives identical frames bit for bit.
        ctx: progress and cancellation.

    Returns:
        (list of n (t, H, W, 3) uint8 RGB arrays, the evaluation-only `SimPrivate`).
    """
    if n < 1:
        raise ValueError(f"generate_rollouts: n should be >= 1, got {n}")
    if t < 2:
        raise ValueError(f"generate_rollouts: t should be >= 2, got {t}")
    ctx = ctx or StageContext()
    renderer = renderer_for(world)
    private = simulate_truth(world, n, t, seed)
    videos = []
    for i, truth in enumerate(private.rollouts):
        ctx.check()
        ctx.progress(i / n, f"rollout {i + 1}/{n}")
        frames = np.empty((t, world.height, world.width, 3), dtype=np.uint8)
        layer = renderer.static_layer(truth.frame_state(0), truth.static_objects())
        for k in range(t):
            frames[k] = renderer.render(truth.frame_state(k), layer=layer)[0]
        videos.append(frames)
    ctx.progress(1.0, f"{n} rollouts")
    return videos, private


def clean_videos(world: WorldSpec, n: int, t: int = 48, seed: int = 0) -> list[np.ndarray]:
    """N CLEAN rollout videos of the task (frames only, no labels or truth): training data for a learned model.

    The same scripted motion as `generate_rollouts` with every rollout labelled "clean", drawn from a random
    stream of its own (so a (world, seed) pair gives different motions than `generate_rollouts`).

    Args:
        world: the scene (`make_world`).
        n: number of rollouts (>= 1).
        t: frames per rollout (>= 2).
        seed: rollout seed; the same (world, n, t, seed) gives identical frames bit for bit.

    Returns:
        list of n (t, H, W, 3) uint8 RGB arrays.
    """
    if n < 1:
        raise ValueError(f"clean_videos: n should be >= 1, got {n}")
    if t < 2:
        raise ValueError(f"clean_videos: t should be >= 2, got {t}")
    renderer = renderer_for(world)
    videos = []
    for i in range(n):
        m: Motion = script_rollout(world, t, "clean", _rng(world, seed, 2, i))
        truth = RolloutTruth(label="clean", params=m.params, poses=m.poses, deform=m.deform, visible=m.visible,
                             T_world_ee=m.ee, gripper_width=m.width, gain=m.gain)
        frames = np.empty((t, world.height, world.width, 3), dtype=np.uint8)
        layer = renderer.static_layer(truth.frame_state(0), truth.static_objects())
        for k in range(t):
            frames[k] = renderer.render(truth.frame_state(k), layer=layer)[0]
        videos.append(frames)
    return videos


def simulate_truth(world: WorldSpec, n: int, t: int, seed: int = 0) -> SimPrivate:
    """The ground truth `generate_rollouts` renders (the same labels and motions), without frames."""
    labels = default_labels(n, _rng(world, seed, 0))
    truths = []
    for i, label in enumerate(labels):
        motion: Motion = script_rollout(world, t, label, _rng(world, seed, 1, i))
        truths.append(RolloutTruth(label=label, params=motion.params, poses=motion.poses, deform=motion.deform,
                                   visible=motion.visible, T_world_ee=motion.ee, gripper_width=motion.width,
                                   gain=motion.gain))
    return SimPrivate(task=world.task, world_seed=world.seed, seed=int(seed), n_frames=int(t),
                      object_names=world.object_names, rollouts=tuple(truths))


def rendered_depth(world: WorldSpec, private: SimPrivate, i: int) -> np.ndarray:
    """(T, H, W) float32 z-depth in metres of rollout i, re-rendered from its stored poses (0 = none)."""
    if not 0 <= i < len(private.rollouts):
        raise IndexError(f"rendered_depth: rollout {i} out of range 0..{len(private.rollouts) - 1}")
    truth = private.rollouts[i]
    renderer = renderer_for(world)
    T = truth.poses.shape[1]
    out = np.empty((T, world.height, world.width), dtype=np.float32)
    layer = renderer.static_layer(truth.frame_state(0), truth.static_objects())
    for k in range(T):
        out[k] = renderer.render(truth.frame_state(k), depth_only=True, layer=layer)[1]
    return out


__all__ = ["SimPrivate", "RolloutTruth", "clean_videos", "generate_rollouts", "rendered_depth", "simulate_truth", "default_labels", "LABELS"]
