"""Synthetic test data for the perception stages: textured layers moving over a textured background.

Independent of pipeline/sim on purpose: every motion here is known exactly.
"""

from __future__ import annotations

import numpy as np

from pipeline.core.types import Camera, Observation, Rollout, RolloutSet

H, W = 240, 320


class Texture:
    """A colour texture made of random plane waves: exact at any subpixel position, no interpolation.

    Sampled on axis-aligned grids (separably), so translation and per-axis scaling are exact.
    """

    def __init__(self, seed: int, n: int = 14, min_wavelength: float = 5.0, max_wavelength: float = 40.0):
        rng = np.random.default_rng(seed)
        lam = np.exp(rng.uniform(np.log(min_wavelength), np.log(max_wavelength), n))
        ang = rng.uniform(0, np.pi, n)
        self.kx = 2 * np.pi / lam * np.cos(ang)
        self.ky = 2 * np.pi / lam * np.sin(ang)
        self.phi = rng.uniform(0, 2 * np.pi, n)
        amp = rng.normal(size=(n, 3))
        self.amp = amp / np.sqrt((amp**2).sum(0, keepdims=True) / 2) * 45.0
        self.mean = rng.uniform(70, 190, size=3)

    def sample(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """(len(ys), len(xs), 3) float32 values at the grid xs (columns) x ys (rows)."""
        ax = self.kx[:, None] * xs[None, :]  # (n, W)
        ay = self.ky[:, None] * ys[None, :] + self.phi[:, None]  # (n, H)
        waves = np.einsum("nh,nw->hwn", np.cos(ay), np.sin(ax)) + np.einsum("nh,nw->hwn", np.sin(ay), np.cos(ax))
        return (waves @ self.amp + self.mean).astype(np.float32)


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """(h, w, 3) float32 in [0, 255] of a `Texture`."""
    return np.clip(Texture(seed).sample(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), 0, 255)


def camera(T_world_cam: np.ndarray | None = None) -> Camera:
    K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
    if T_world_cam is None:
        # Looking down at the table from 1 m, slightly tilted, camera x = world x.
        th = np.deg2rad(160.0)
        R = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
        T_world_cam = np.eye(4)
        T_world_cam[:3, :3] = R
        T_world_cam[:3, 3] = [0.3, -0.35, 1.0]
    return Camera(K=K, T_world_cam=T_world_cam, width=W, height=H)


class Shape:
    """A textured disc or square at `center` (frame pixels), moved and scaled by the renderer."""

    def __init__(self, kind: str, center: tuple[float, float], size: float, seed: int):
        self.kind, self.center, self.size = kind, np.asarray(center, dtype=np.float64), float(size)
        self.texture = Texture(seed, min_wavelength=4.0, max_wavelength=20.0)

    def draw(self, img: np.ndarray, offset: np.ndarray, scale=(1.0, 1.0)) -> None:
        """Composite onto `img` (H, W, 3) float32, antialiased, exact at subpixel offsets."""
        sx, sy = scale
        c = self.center + offset
        ext = self.size * max(sx, sy) * 1.5 + 2
        x0, x1 = int(max(np.floor(c[0] - ext), 0)), int(min(np.ceil(c[0] + ext), W))
        y0, y1 = int(max(np.floor(c[1] - ext), 0)), int(min(np.ceil(c[1] + ext), H))
        if x0 >= x1 or y0 >= y1:
            return
        xs = np.arange(x0, x1, dtype=np.float64)
        ys = np.arange(y0, y1, dtype=np.float64)
        ox = (xs - c[0]) / sx  # object coordinates
        oy = (ys - c[1]) / sy
        if self.kind == "disc":
            r = np.hypot(ox[None, :], oy[:, None])
            alpha = np.clip(self.size - r + 0.5, 0, 1)
        else:
            ax = np.clip(self.size - np.abs(ox) + 0.5, 0, 1)
            ay = np.clip(self.size - np.abs(oy) + 0.5, 0, 1)
            alpha = ay[:, None] * ax[None, :]
        tex = self.texture.sample(ox + self.center[0], oy + self.center[1])
        a = alpha[..., None].astype(np.float32)
        img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - a) + tex * a


def render(
    background: Texture,
    shapes: list[Shape],
    offsets: list[np.ndarray],
    scales: list[np.ndarray] | None = None,
    present: list[np.ndarray] | None = None,
    camera_shift: np.ndarray | None = None,
    T: int | None = None,
) -> np.ndarray:
    """(T, H, W, 3) uint8 frames.

    Args:
        background: the background texture (moves only with the camera).
        shapes: the objects.
        offsets: per shape (T, 2) translation in px of the object at frame t.
        scales: per shape (T, 2) scale (sx, sy) about its centre (deformation).
        present: per shape (T,) bool; False = the object is not drawn (disappearance).
        camera_shift: (T, 2) global image translation (the whole scene moves by it).
    """
    if T is None:
        T = offsets[0].shape[0] if offsets else camera_shift.shape[0]
    frames = np.zeros((T, H, W, 3), np.uint8)
    xs, ys = np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)
    static_bg = background.sample(xs, ys) if camera_shift is None else None
    for t in range(T):
        cs = np.zeros(2) if camera_shift is None else np.asarray(camera_shift[t], dtype=np.float64)
        img = static_bg.copy() if static_bg is not None else background.sample(xs - cs[0], ys - cs[1])
        for n, shape in enumerate(shapes):
            if present is not None and not present[n][t]:
                continue
            scale = (1.0, 1.0) if scales is None else scales[n][t]
            shape.draw(img, offsets[n][t] + cs, scale)
        frames[t] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return frames


def smooth_path(T: int, start=(0.0, 0.0), velocity=(1.2, 0.6), accel=(0.0, 0.0)) -> np.ndarray:
    t = np.arange(T, dtype=np.float64)[:, None]
    return np.asarray(start) + np.asarray(velocity) * t + 0.5 * np.asarray(accel) * t**2


def rollout_set(videos: list[np.ndarray]) -> RolloutSet:
    return RolloutSet(
        rollouts=tuple(Rollout(index=i, frames=v, fps=8.0, backend="test:synthetic") for i, v in enumerate(videos)),
        backend="test:synthetic",
        seed=0,
    )


def plane_depth(cam: Camera, n_world=(0.0, 0.0, 1.0), d_world: float = 0.0) -> np.ndarray:
    """(H, W) float32 depth (camera z) of the plane n . x = d seen by `cam`."""
    K = cam.K
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # camera, z = 1
    R, o = cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3]
    n = np.asarray(n_world, dtype=np.float64)
    denom = rays @ (R.T @ n)
    z = (d_world - n @ o) / denom
    return np.where(z > 0, z, 0).astype(np.float32)


def tabletop_observation() -> Observation:
    """A table plane with two boxes (as raised depth) and their instance masks."""
    cam = camera()
    depth = plane_depth(cam)
    masks = np.zeros((H, W), np.int32)
    masks[80:130, 60:120] = 3
    masks[100:170, 190:260] = 7
    depth = depth.copy()
    depth[masks == 3] -= 0.05
    depth[masks == 7] -= 0.08
    depth[0:10, :] = 0.0  # a strip of invalid depth
    rgb = render(Texture(1), [], [], T=1)[0]
    rgb[masks == 3] = (200, 40, 40)
    rgb[masks == 7] = (40, 200, 40)
    return Observation(
        rgb=rgb,
        depth=depth,
        camera=cam,
        instruction="stack the red block on the green block",
        instance_masks=masks,
        instance_names={3: "red_block", 7: "green_block"},
        backend="test:synthetic",
    )
