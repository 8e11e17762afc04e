"""Small synthetic instances of every stage dataclass (shared by tests/store and tests/rerun)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.core import types as t
from pipeline.core.video import decode_mp4, encode_mp4

H, W = 48, 64
K_PTS = 4
T_FRAMES = 6


def textured_frames(n: int, h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    """(n, h, w, 3) uint8 frames: a smooth texture with a moving square (compresses like a scene)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([(xx * 3) % 256, (yy * 5) % 256, ((xx + yy) * 2) % 256], -1).astype(np.float64)
    base += rng.normal(0, 6, base.shape)
    frames = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        f = base.copy()
        x0 = int(i * (w - 12) / max(n - 1, 1))
        f[h // 3 : h // 3 + 10, x0 : x0 + 10] = (20, 200, 40)
        frames[i] = np.clip(f, 0, 255).astype(np.uint8)
    return frames


def camera() -> t.Camera:
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], float)  # looking down
    T[:3, 3] = (0.3, 0.0, 0.9)
    return t.Camera(K=K, T_world_cam=T, width=W, height=H)


def observation() -> t.Observation:
    rng = np.random.default_rng(1)
    depth = np.full((H, W), 0.9, np.float32) - rng.random((H, W), dtype=np.float32) * 0.05
    depth[0, 0] = 0.0
    masks = np.zeros((H, W), np.int32)
    masks[10:20, 10:20] = 1
    masks[25:35, 30:40] = 2
    return t.Observation(
        rgb=textured_frames(1)[0], depth=depth, camera=camera(), instruction="stack the green block on the red one",
        instance_masks=masks, instance_names={1: "green_block", 2: "red_block"}, backend="embedded:sim-tabletop",
        task="stack",
    )


def keypoints() -> t.Keypoints:
    uv = np.array([[12.0, 14.0], [18.5, 11.0], [33.0, 28.0], [38.0, 30.25]])
    xyz = np.array([[0.1, 0.2, 0.05], [0.12, 0.21, 0.05], [0.3, -0.1, 0.02], [0.31, -0.12, 0.02]])
    return t.Keypoints(
        uv=uv, xyz=xyz, instance_ids=np.array([1, 1, 2, 2], np.int32),
        object_names=("green_block", "green_block", "red_block", "red_block"),
        kinds=("interior", "extremum", "interior", "extremum"), annotated_rgb=textured_frames(1, seed=3)[0],
        crowded=((0, 1),), backend="embedded:sim-masks", version=2,
    )


PROGRAM = '''def above(end_effector, keypoints):
    """green above red"""
    return keypoints[2, 2] + 0.05 - keypoints[0, 2]
'''


def program(version: int = 1) -> t.ConstraintProgram:
    return t.ConstraintProgram(
        source=PROGRAM, constraints=(t.ConstraintSpec("above", "green above red", "goal", 1, lineno=1),
                                     t.ConstraintSpec("bad", "", "path", 1, enabled=False, error="NameError: x")),
        num_stages=1, stage_bounds=(0.0, 1.0), grasp_keypoint=0, grasp_keypoints=(0,), release_keypoints=(-1,),
        version=version, parent_version=None if version == 1 else version - 1, origin="vlm",
        backend="embedded:recorded-program",
    )


def rollout(i: int, n_frames: int = T_FRAMES) -> t.Rollout:
    data = encode_mp4(textured_frames(n_frames, seed=10 + i), fps=8.0)
    return t.Rollout(index=i, frames=decode_mp4(data), fps=8.0, backend="embedded:sim-rollouts", video_mp4=data)


def rollout_set(n: int = 3) -> t.RolloutSet:
    return t.RolloutSet(rollouts=tuple(rollout(i) for i in range(n)), backend="embedded:sim-rollouts", seed=7)


def plausibility(n: int = 3) -> t.Plausibility:
    return t.Plausibility(s_vis=np.linspace(0.1, 0.3, n), per_anchor=np.arange(n * 2, dtype=float).reshape(n, 2),
                          anchors=np.array([2, 4]), context=2, predict=1, backend="embedded:latent-world-model@000000000000")


def track2d(i: int = 0) -> t.Track2D:
    rng = np.random.default_rng(i)
    uv = 10 + rng.random((T_FRAMES, K_PTS, 2)) * 30
    vis = np.ones((T_FRAMES, K_PTS), bool)
    vis[3, 1] = False
    return t.Track2D(rollout=i, uv=uv, visible=vis, fb_error=rng.random((T_FRAMES, K_PTS)), backend="embedded:lk")


def track3d(i: int = 0) -> t.Track3D:
    rng = np.random.default_rng(100 + i)
    res = np.full((H, W), np.nan, np.float32)
    res[5:10, 5:10] = 0.001
    fit = t.DepthFit(alpha=1.02, beta=-0.01, residual_rmse=0.002, inlier_fraction=0.97, residual_map=res, space="depth")
    return t.Track3D(rollout=i, xyz=rng.random((T_FRAMES, K_PTS, 3)), valid=np.ones((T_FRAMES, K_PTS), bool),
                     depth_fit=fit, backend="embedded:affine-corrupted-sim-depth")


def diagnostics(i: int = 0) -> t.Diagnostics:
    return t.Diagnostics(rollout=i, first_frame_error=0.01, camera_motion_px=np.linspace(0, 2, T_FRAMES),
                         camera_motion_max_px=2.0)


def rollout_cost(i: int = 0) -> t.RolloutCost:
    values = np.linspace(-0.1, 0.05, T_FRAMES * 2).reshape(T_FRAMES, 2)
    values[1, 1] = np.nan
    return t.RolloutCost(rollout=i, total=0.0025, per_constraint={"above": 0.0025, "bad": math.nan},
                         values=values, violations=(t.Violation("above", (4, 5), 0.05, 0.0025),),
                         errors={"bad": "NameError: x"})


def selection() -> t.Selection:
    d = (t.Decision(0, 0, 0.1, True, 0.01, "rejected", "cost 0.01 > eps 0.002"),
         t.Decision(2, 1, 0.2, True, 0.001, "accepted", "cost 0.001 <= eps 0.002"),
         t.Decision(1, 2, 0.3, False, None, "not-lifted", "an earlier rollout was accepted"))
    return t.Selection(accepted=2, decisions=d, eps=0.002, order=(0, 2, 1), lifted_order=(0, 2),
                       fallback="none", use_diagnostics=False)


def grasp() -> t.Grasp:
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.2, 0.06)
    return t.Grasp(T_world_grasp=T, width=0.04, quality=0.8, object_name="green_block",
                   contacts=np.array([[0.08, 0.2, 0.06], [0.12, 0.2, 0.06]]), candidates=12, backend="embedded:antipodal")


def trajectory(source: str = "retarget:2", offset: float = 0.0) -> t.Trajectory:
    Ts = np.repeat(np.eye(4)[None], T_FRAMES, 0)
    Ts[:, 0, 3] = np.linspace(0.1, 0.3, T_FRAMES) + offset
    Ts[:, 2, 3] = 0.06 + 0.1 * np.sin(np.linspace(0, np.pi, T_FRAMES))
    return t.Trajectory(T_world_ee=Ts, T_world_obj=np.repeat(np.eye(4)[None], T_FRAMES, 0),
                        fit_residual=np.zeros(T_FRAMES), source=source)


def opt_trace(iters: int = 4) -> t.OptTrace:
    it = np.zeros((iters, T_FRAMES, 6))
    it[:, :, 0] = np.linspace(0.1, 0.3, T_FRAMES)[None] + np.linspace(0, 0.02, iters)[:, None]
    return t.OptTrace(iterates=it, objective=np.linspace(1.0, 0.1, iters),
                      constraint_costs=np.stack([np.linspace(0.5, 0.0, iters), np.linspace(0.2, 0.1, iters)], 1),
                      fidelity=np.linspace(0, 0.01, iters), constraint_names=("above", "bad"), message="Optimization terminated successfully",
                      success=True, nit=iters - 1, nfev=20, njev=4, duration_s=0.05,
                      params={"lam": 1.0, "ftol": 1e-9, "bounds": (0.0, 1.0), "nan": math.nan, "inf": -math.inf})


def verdict(success: bool = True, source: str = "kinematic-sim") -> t.Verdict:
    return t.Verdict(success=success, source=source,
                     details={"distance_m": 0.004, "threshold_m": 0.01, "per_frame": np.zeros(3)}, reason="on top")


def all_outputs() -> dict[str, object]:
    """One instance of every dataclass of pipeline.core.types, keyed by class name."""
    return {
        "Camera": camera(), "Observation": observation(), "Keypoints": keypoints(),
        "ConstraintSpec": program().constraints[0], "ConstraintProgram": program(), "Rollout": rollout(0),
        "RolloutSet": rollout_set(), "Plausibility": plausibility(), "Track2D": track2d(), "DepthFit": track3d().depth_fit,
        "Track3D": track3d(), "Diagnostics": diagnostics(), "Violation": rollout_cost().violations[0],
        "RolloutCost": rollout_cost(), "Decision": selection().decisions[0], "Selection": selection(), "Grasp": grasp(),
        "Trajectory": trajectory(), "OptTrace": opt_trace(), "Verdict": verdict(),
    }
