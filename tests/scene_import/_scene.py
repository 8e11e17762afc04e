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
