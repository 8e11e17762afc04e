"""A real-looking scene on disk, made from the embedded tabletop: RGB, depth, K, T, masks, videos."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.constraints.embedded import recorded_program
from pipeline.core.types import Observation
from pipeline.sim import generate_rollouts, make_world, observe, rendered_depth


@dataclass
class SceneFiles:
    root: Path
    obs: Observation
    world: object
    rgb: Path
    depth_png: Path
    depth_npy: Path
    K_txt: Path
    K_json: Path
    T_txt: Path
    masks: list[Path]  # one binary PNG per object, named by the object
    labels: Path  # one label PNG with a names sidecar
    extra: dict = field(default_factory=dict)


def write_scene(root: Path, task: str = "stack", seed: int = 0) -> SceneFiles:
    root.mkdir(parents=True, exist_ok=True)
    world = make_world(task, seed)
    obs = observe(world)
    rgb = root / "rgb.png"
    cv2.imwrite(str(rgb), cv2.cvtColor(obs.rgb, cv2.COLOR_RGB2BGR))
    depth_png = root / "depth.png"
    cv2.imwrite(str(depth_png), np.round(obs.depth * 1000.0).astype(np.uint16))
    depth_npy = root / "depth.npy"
    np.save(depth_npy, obs.depth.astype(np.float32))
    K = obs.camera.K
    K_txt = root / "K.txt"
    np.savetxt(K_txt, K)
    K_json = root / "K.json"
    K_json.write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}))
    T_txt = root / "T_base_cam.txt"
    np.savetxt(T_txt, obs.camera.T_world_cam)
    masks = []
    for iid, name in sorted(obs.instance_names.items()):
        p = root / f"{name}.png"
        cv2.imwrite(str(p), ((obs.instance_masks == iid) * 255).astype(np.uint8))
        masks.append(p)
    labels = root / "labels.png"
    cv2.imwrite(str(labels), obs.instance_masks.astype(np.uint8))
    (root / "labels.json").write_text(json.dumps({str(k): v for k, v in obs.instance_names.items()}))
    return SceneFiles(root, obs, world, rgb, depth_png, depth_npy, K_txt, K_json, T_txt, masks, labels)


def write_video(path: Path, frames: np.ndarray, fps: float, size: tuple[int, int] | None = None) -> None:
    """RGB frames to an mp4v file, resized to size (W, H) if given."""
    h, w = frames.shape[1:3]
    W, H = size or (w, h)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (W, H))
    assert writer.isOpened()
    for f in frames:
        if (W, H) != (w, h):
            f = cv2.resize(f, (W, H), interpolation=cv2.INTER_LINEAR)
        writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
    writer.release()


def write_rollouts(scene: SceneFiles, n: int = 3, t: int = 37, fps: float = 10.0, size=(400, 300),
                   seed: int = 0) -> tuple[Path, Path]:
    """n simulator rollouts as mp4 of another size and fps, plus their depth as (T, H, W) .npy each."""
    vids, deps = scene.root / "videos", scene.root / "video_depth"
    vids.mkdir(exist_ok=True)
    deps.mkdir(exist_ok=True)
    frames, private = generate_rollouts(scene.world, n=n, t=t, seed=seed)
    for i, fr in enumerate(frames):
        write_video(vids / f"rollout_{i}.mp4", fr, fps, size)
        d = rendered_depth(scene.world, private, i)
        d = np.stack([cv2.resize(x, size, interpolation=cv2.INTER_NEAREST) for x in d])
        np.save(deps / f"rollout_{i}.npy", d.astype(np.float32))
    scene.extra["private"] = private
    return vids, deps


def write_program(scene: SceneFiles, keypoints) -> Path:
    """The embedded VLM's program over these keypoints, as a .py file naming its grasp keypoint."""
    source, meta = recorded_program(scene.world, keypoints)
    p = scene.root / "program.py"
    p.write_text(source + f"\n\ngrasp_keypoint = {meta['grasp_keypoint']}\n")
    return p


def truth_tracks(scene: SceneFiles, keypoints) -> tuple[np.ndarray, np.ndarray]:
    """The written rollouts' true keypoint tracks (test-only truth): xyz (N, T_src, K, 3) and the visibility
    of each keypoint's object (N, T_src, K). Needs `write_rollouts` first."""
    from pipeline.sim._truth import keypoint_tracks  # truth: tests may read it, the pipeline never does

    private = scene.extra["private"]
    world = scene.world
    xyz, vis = [], []
    for i in range(len(private.rollouts)):
        xyz.append(keypoint_tracks(world, private, i, keypoints))
        seen = np.ones(xyz[-1].shape[:2], dtype=bool)
        for k, name in enumerate(keypoints.object_names):
            if name in world.object_names:
                seen[:, k] = private.rollouts[i].visible[world.index(name)]
        vis.append(seen)
    return np.stack(xyz), np.stack(vis)


def write_tracks2d(scene: SceneFiles, keypoints, path: Path, size=(400, 300)) -> Path:
    """CoTracker-style 2D tracks of the written rollouts in the source videos' pixels (`size` (W, H), same
    aspect as the observation): tracks (N, T_src, K, 2), visibility (N, T_src, K)."""
    from pipeline.depth.lifting import project  # appended helpers import what they use here

    xyz, vis = truth_tracks(scene, keypoints)
    N, T, K, _ = xyz.shape
    uv, z = project(xyz.reshape(-1, 3), scene.obs.camera)
    uv = uv.reshape(N, T, K, 2)
    s = size[0] / scene.obs.rgb.shape[1]
    uv_src = (uv + 0.5) * s - 0.5
    np.savez(path, tracks=uv_src.astype(np.float32), visibility=vis & (z.reshape(N, T, K) > 0))
    return path


def write_tracks3d(scene: SceneFiles, keypoints, path: Path, t: int | None = None) -> Path:
    """World-frame 3D tracks of the written rollouts: xyz (N, T, K, 3) and valid (N, T, K); with `t`, resampled
    to t frames at the videos' source indices."""
    from pipeline.rollouts.frames import resample_plan  # appended helpers import what they use here

    xyz, vis = truth_tracks(scene, keypoints)
    if t is not None:
        idx = resample_plan(xyz.shape[1], (4, 3), t, (4, 3))["indices"]
        xyz, vis = xyz[:, idx], vis[:, idx]
    np.savez(path, xyz=xyz, valid=vis)
    return path


def write_vlm_answer(scene: SceneFiles, keypoints, path: Path) -> Path:
    """The embedded VLM's program as a chat model would answer: prose around a ```python block."""
    source, meta = recorded_program(scene.world, keypoints)
    path.write_text("Here are the constraints for the task.\n\n```python\n" + source
                    + f"\ngrasp_keypoint = {meta['grasp_keypoint']}\n```\n\nThe gripper grasps keypoint "
                    f"{meta['grasp_keypoint']}.\n")
    return path
