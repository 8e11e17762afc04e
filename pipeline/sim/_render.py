"""CPU ray-cast rendering of the tabletop: RGB (Lambert + ambient + a little specular, cast shadows),
z-depth in metres and the instance mask.

The table (the plane z = 0) is analytic and precomputed once per world; only the pixels whose rays
can meet an object, the gripper or their shadows are cast, with an open3d ``RaycastingScene`` built
per frame from the posed meshes (a few thousand triangles; building it takes well under a
millisecond). Ray directions are scaled so that the ray parameter is the camera z-depth.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from pipeline._native import ensure_native_libraries
from pipeline.sim import _geometry as geo
from pipeline.sim._world import TABLE_X, TABLE_Y, WorldSpec

ensure_native_libraries()
import open3d as o3d  # noqa: E402
import open3d.core as o3c  # noqa: E402

GRIPPER_ID = -1  # instance id of gripper pixels in the internal mask (0 in anything public)

LIGHT_DIR = np.array([0.25, 0.45, 1.0]) / np.linalg.norm([0.25, 0.45, 1.0])  # towards the light
AMBIENT = 0.38
DIFFUSE = 0.62
SHADOW_KEEP = 0.12  # fraction of the diffuse light left in a shadow

# (specular strength, shininess, texture amplitude) per material
MATERIALS: dict[str, tuple[float, float, float]] = {
    "matte": (0.0, 1.0, 0.10),
    "plastic": (0.12, 40.0, 0.09),
    "metal": (0.35, 24.0, 0.06),
    "wood": (0.04, 10.0, 0.16),
    "gripper": (0.25, 30.0, 0.0),
}
_MATERIAL_CODE = {name: i for i, name in enumerate(MATERIALS)}

TABLE_COLOR = np.array([0.63, 0.46, 0.31])
TARGET_COLOR = np.array([0.85, 0.10, 0.10])

# Gripper (TCP frame: x closing, z approach; fingers reach slightly past the TCP).
FINGER_T, FINGER_W, FINGER_L, FINGER_TIP = 0.010, 0.022, 0.052, 0.006
GRIPPER_OPEN = 0.085


@dataclass
class FrameState:
    """What one rendered frame shows."""

    poses: np.ndarray  # (M, 4, 4) object poses
    deform: np.ndarray | None = None  # (M, 3, 3) linear map applied in each object's frame
    visible: np.ndarray | None = None  # (M,) bool
    T_world_ee: np.ndarray | None = None  # (4, 4) gripper TCP pose, None = no gripper
    gripper_width: float = GRIPPER_OPEN
    gain: float = 1.0  # global brightness (a VGM's lighting flicker)


def _gripper_parts(width: float) -> list[tuple[tuple[float, ...], tuple[float, float, float], tuple[float, float, float]]]:
    """(box size, bottom-centre offset, colour) of the gripper's boxes in the TCP frame."""
    w = float(np.clip(width, 0.0, GRIPPER_OPEN))
    x = w / 2 + FINGER_T / 2
    z0 = FINGER_TIP - FINGER_L  # z of the finger root (negative: towards the wrist)
    palm_w = GRIPPER_OPEN + 2 * FINGER_T + 0.01
    finger = (0.16, 0.16, 0.18)
    return [
        ((FINGER_T, FINGER_W, FINGER_L), (-x, 0.0, z0), finger),
        ((FINGER_T, FINGER_W, FINGER_L), (x, 0.0, z0), finger),
        ((palm_w, 0.034, 0.022), (0.0, 0.0, z0 - 0.022), (0.30, 0.31, 0.34)),
        ((0.05, 0.05, 0.16), (0.0, 0.0, z0 - 0.18), (0.75, 0.76, 0.78)),
    ]


def gripper_boxes(T_world_ee: np.ndarray, width: float) -> list[tuple[np.ndarray, tuple[float, ...]]]:
    """(pose of the box's bottom centre, size) of each gripper box, for contact checks.

    The boxes' z axes point against the approach (the part frame is flipped) so `penetration`
    works with their bottom-centre convention.
    """
    out = []
    for size, off, _ in _gripper_parts(width):
        out.append((T_world_ee @ geo.pose(None, off), size))
    return out


class Renderer:
    """Renders frames of one world. Build once per world (rays, table image, meshes), call often."""

    def __init__(self, world: WorldSpec):
        self.world = world
        cam = world.camera
        W, H = cam.width, cam.height
        self.W, self.H = W, H
        K, T = cam.K, cam.T_world_cam
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        self.origin = T[:3, 3].copy()
        self.dirs = d_cam @ T[:3, :3].T  # (H*W, 3); ray parameter = z-depth
        self.T_cam_world = geo.inv_pose(T)
        self.K = K
        rays = np.concatenate([np.broadcast_to(self.origin, self.dirs.shape), self.dirs], 1)
        self.rays = rays.astype(np.float32)
        self._table(world)
        self._meshes(world)

    # ------------------------------------------------------------------ static parts

    def _table(self, world: WorldSpec) -> None:
        dz = self.dirs[:, 2]
        t = np.where(dz < -1e-9, -self.origin[2] / np.where(dz < -1e-9, dz, -1.0), np.inf)
        p = self.origin + t[:, None] * self.dirs
        inside = np.isfinite(t) & (p[:, 0] >= TABLE_X[0]) & (p[:, 0] <= TABLE_X[1]) & (p[:, 1] >= TABLE_Y[0]) & (p[:, 1] <= TABLE_Y[1])
        self.table_depth = np.where(inside, t, 0.0).astype(np.float32)
        self.table_t = np.where(inside, t, np.inf)
        x, y = p[:, 0], p[:, 1]
        x = np.where(inside, x, 0.0)
        y = np.where(inside, y, 0.0)
        grain = np.sin(2 * np.pi * (x * 28.0 + 1.2 * np.sin(2 * np.pi * y * 1.7) + 0.35 * np.sin(2 * np.pi * y * 7.3)))
        speck = np.sin(2 * np.pi * (37.0 * x + 23.0 * y)) * np.sin(2 * np.pi * (19.0 * x - 41.0 * y))
        plank = np.abs(((x + 2.0) % 0.125) - 0.0625) > 0.0605
        albedo = TABLE_COLOR[None, :] * (1.0 + 0.07 * grain + 0.05 * speck)[:, None]
        albedo[plank] *= 0.72
        grid = (np.abs(((y + 2.0) % 0.10) - 0.05) > 0.0488)
        albedo[grid & ~plank] *= 0.86
        if "target_xy" in world.params:
            tx, ty = world.params["target_xy"]
            rr = np.hypot(x - tx, y - ty)
            R = world.params.get("target_radius", 0.03)
            ring = (np.abs(rr - R) < 0.0035) | (rr < 0.006)
            cross = ((np.abs(x - tx) < 0.0022) | (np.abs(y - ty) < 0.0022)) & (rr < R + 0.012)
            albedo[ring | cross] = TARGET_COLOR
        albedo[~inside] = (0.18, 0.18, 0.20)
        lam = AMBIENT + DIFFUSE * LIGHT_DIR[2]
        self.table_albedo = albedo
        self.table_lit = albedo * lam
        self.table_shadow = albedo * (AMBIENT + SHADOW_KEEP * DIFFUSE * LIGHT_DIR[2])

    def _meshes(self, world: WorldSpec) -> None:
        colors, mats = [], []
        self.obj_V, self.obj_F, self.obj_part = [], [], []
        for o in world.objects:
            Vs, Fs, Ps, n = [], [], [], 0
            for p in o.parts:
                V, F = geo.part_mesh(p.kind, p.size)
                Vs.append(V + np.array(p.offset))
                Fs.append(F + n)
                Ps.append(np.full(len(F), len(colors)))
                colors.append(p.color)
                mats.append(_MATERIAL_CODE[p.material])
                n += len(V)
            self.obj_V.append(np.concatenate(Vs))
            self.obj_F.append(np.concatenate(Fs))
            self.obj_part.append(np.concatenate(Ps))
        self.n_obj_parts = len(colors)
        for _, _, c in _gripper_parts(GRIPPER_OPEN):
            colors.append(c)
            mats.append(_MATERIAL_CODE["gripper"])
        self.part_color = np.array(colors)
        self.part_mat = np.array(mats)
        self.mat_spec = np.array([m[0] for m in MATERIALS.values()])
        self.mat_shin = np.array([m[1] for m in MATERIALS.values()])
        self.mat_tex = np.array([m[2] for m in MATERIALS.values()])
        self.box_V, self.box_F = geo.box_mesh((1.0, 1.0, 1.0))

    # ------------------------------------------------------------------ per frame

    def _assemble(self, st: FrameState):
        M = len(self.obj_V)
        Vs, Fs, inst, part = [], [], [], []
        n = 0
        mats = []
        for m in range(M):
            if st.visible is not None and not st.visible[m]:
                mats.append(None)
                continue
            A = np.eye(3) if st.deform is None else st.deform[m]
            T = st.poses[m]
            Vw = (self.obj_V[m] @ A.T) @ T[:3, :3].T + T[:3, 3]
            Vs.append(Vw)
            Fs.append(self.obj_F[m] + n)
            inst.append(np.full(len(self.obj_F[m]), m + 1))
            part.append(self.obj_part[m])
            n += len(Vw)
            mats.append((T, A))
        if st.T_world_ee is not None:
            for k, (size, off, _) in enumerate(_gripper_parts(st.gripper_width)):
                Vw = geo.apply(st.T_world_ee, self.box_V * np.array(size) + np.array(off))
                Vs.append(Vw)
                Fs.append(self.box_F + n)
                inst.append(np.full(12, GRIPPER_ID))
                part.append(np.full(12, self.n_obj_parts + k))
                n += 8
        if not Vs:
            return None
        return np.concatenate(Vs), np.concatenate(Fs), np.concatenate(inst), np.concatenate(part), mats

    def _ray_subset(self, V: np.ndarray, F: np.ndarray, inst: np.ndarray) -> np.ndarray:
        """Flat indices of the pixels inside the image boxes of each body and of its shadow."""
        sel = np.zeros((self.H, self.W), dtype=bool)
        shadow = V - LIGHT_DIR[None, :] * (np.maximum(V[:, 2], 0.0) / LIGHT_DIR[2])[:, None]
        vert_inst = np.zeros(len(V), dtype=np.int64)
        vert_inst[F.ravel()] = np.repeat(inst, 3)
        for i in np.unique(inst):
            P = np.concatenate([V[vert_inst == i], shadow[vert_inst == i]])
            pc = geo.apply(self.T_cam_world, P)
            if np.any(pc[:, 2] < 0.02):
                return np.arange(self.H * self.W)
            uu = self.K[0, 0] * pc[:, 0] / pc[:, 2] + self.K[0, 2]
            vv = self.K[1, 1] * pc[:, 1] / pc[:, 2] + self.K[1, 2]
            u0, u1 = int(max(np.floor(uu.min()) - 2, 0)), int(min(np.ceil(uu.max()) + 3, self.W))
            v0, v1 = int(max(np.floor(vv.min()) - 2, 0)), int(min(np.ceil(vv.max()) + 3, self.H))
            if u0 < u1 and v0 < v1:
                sel[v0:v1, u0:u1] = True
        return np.flatnonzero(sel)

    def render(self, st: FrameState, depth_only: bool = False) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """(rgb (H,W,3) uint8 or None, depth (H,W) float32 metres (0 = nothing), mask (H,W) int32).

        The mask holds instance ids (0 = table/background, -1 = gripper).
        """
        H, W = self.H, self.W
        depth = self.table_depth.copy()
        mask = np.zeros(H * W, dtype=np.int32)
        rgb = None if depth_only else self.table_lit.copy()
        built = self._assemble(st)
        if built is not None:
            V, F, inst, part, mats = built
            idx = self._ray_subset(V, F, inst)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3c.Tensor(V.astype(np.float32)), o3c.Tensor(F.astype(np.uint32)))
            ans = scene.cast_rays(o3c.Tensor(self.rays[idx]))
            t = ans["t_hit"].numpy().astype(np.float64)
            hit = np.isfinite(t) & (t < self.table_t[idx])
            hi = idx[hit]
            pid = ans["primitive_ids"].numpy()[hit].astype(np.int64)
            depth[hi] = t[hit]
            mask[hi] = inst[pid]
            if not depth_only:
                self._shade(rgb, st, scene, idx, hit, t, pid, ans["primitive_normals"].numpy()[hit], inst, part, mats)
        depth = depth.reshape(H, W)
        mask = mask.reshape(H, W)
        if depth_only:
            return None, depth, mask
        img = np.clip(rgb * st.gain, 0.0, 1.0).reshape(H, W, 3)
        return np.round(img * 255.0).astype(np.uint8), depth, mask

    def _shade(self, rgb, st, scene, idx, hit, t, pid, normals, inst, part, mats) -> None:
        d = self.dirs[idx]
        # Shadow rays from every cast pixel: objects' hits and the table behind them.
        tt = np.where(hit, t, self.table_t[idx])
        valid = np.isfinite(tt)
        P = self.origin + np.where(valid, tt, 0.0)[:, None] * d
        n_all = np.zeros_like(P)
        n_all[:, 2] = 1.0
        nh = normals.astype(np.float64)
        flip = np.einsum("ij,ij->i", nh, d[hit]) > 0
        nh[flip] *= -1.0
        n_all[hit] = nh
        orig = P + n_all * 2e-4
        srays = np.concatenate([orig, np.broadcast_to(LIGHT_DIR, orig.shape)], 1).astype(np.float32)
        s_hit = np.isfinite(scene.cast_rays(o3c.Tensor(srays))["t_hit"].numpy()) & valid
        # Table pixels in shadow.
        tab = ~hit & s_hit
        rgb[idx[tab]] = self.table_shadow[idx[tab]]
        if not hit.any():
            return
        ppart = part[pid]
        base = self.part_color[ppart]
        mat = self.part_mat[ppart]
        # Texture from the hit point in the object's own frame, so it moves with the object.
        Ph = P[hit]
        tex = np.ones(len(Ph))
        pinst = inst[pid]
        for m in np.unique(pinst):
            if m <= 0 or mats[m - 1] is None:
                continue
            T, A = mats[m - 1]
            sel = pinst == m
            loc = (Ph[sel] - T[:3, 3]) @ T[:3, :3]
            loc = np.linalg.solve(A, loc.T).T if not np.allclose(A, np.eye(3)) else loc
            tex[sel] = 1.0 + self.mat_tex[mat[sel]] * _pattern(loc, mat[sel] == _MATERIAL_CODE["wood"], m)
        ndl = np.maximum(nh @ LIGHT_DIR, 0.0)
        lit = AMBIENT + DIFFUSE * ndl * np.where(s_hit[hit], SHADOW_KEEP, 1.0)
        view = -d[hit] / np.linalg.norm(d[hit], axis=1, keepdims=True)
        half = view + LIGHT_DIR
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        spec = self.mat_spec[mat] * np.maximum(np.einsum("ij,ij->i", nh, half), 0.0) ** self.mat_shin[mat]
        spec *= ~s_hit[hit]
        rgb[idx[hit]] = base * (tex * lit)[:, None] + spec[:, None]


def _pattern(p: np.ndarray, wood: np.ndarray, seed: int) -> np.ndarray:
    """A fixed texture in [-1, 1] over object-frame points (speckle; grain along x for wood)."""
    ph = 0.7 * seed
    speck = (np.sin(2 * np.pi * (61.0 * p[:, 0] + 37.0 * p[:, 1] + 43.0 * p[:, 2]) + ph)
             * np.sin(2 * np.pi * (-29.0 * p[:, 0] + 71.0 * p[:, 1] + 53.0 * p[:, 2]) + 2 * ph))
    grain = np.sin(2 * np.pi * (90.0 * p[:, 1] + 70.0 * p[:, 2] + 0.8 * np.sin(2 * np.pi * 14.0 * p[:, 0])))
    return np.where(wood, 0.6 * grain + 0.4 * speck, speck)


_CACHE: "OrderedDict[str, Renderer]" = OrderedDict()


def renderer_for(world: WorldSpec) -> Renderer:
    """A cached `Renderer` for this world (keyed by its full spec)."""
    key = json.dumps(world.to_dict(), sort_keys=True)
    r = _CACHE.get(key)
    if r is None:
        r = Renderer(world)
        _CACHE[key] = r
        while len(_CACHE) > 6:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return r


def render(world: WorldSpec, poses: np.ndarray, **kwargs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render `world` with objects at `poses` (M, 4, 4); keyword arguments are `FrameState` fields."""
    rgb, depth, mask = renderer_for(world).render(FrameState(poses=np.asarray(poses, dtype=np.float64), **kwargs))
    return rgb, depth, mask
