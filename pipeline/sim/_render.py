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

import cv2
import numpy as np

from pipeline.core.native import ensure_native_libraries
from pipeline.core.types import Observation
from pipeline.sim import _geometry as geo
from pipeline.sim._world import TABLE_X, TABLE_Y, WorldSpec

ensure_native_libraries()
import open3d as o3d  # noqa: E402
import open3d.core as o3c  # noqa: E402

TARGET_NAME = "target"  # instance name of the painted target mark (place-securely)
GRIPPER_ID = -1  # instance id of gripper pixels in the internal mask (0 in anything public)

LIGHT_DIR = np.array([0.25, 0.45, 1.0]) / np.linalg.norm([0.25, 0.45, 1.0])  # towards the light
AMBIENT = 0.38
DIFFUSE = 0.62
SHADOW_KEEP = 0.30  # fraction of the diffuse light left in a shadow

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
GRIPPER_SHADOW_BELOW = 0.30  # metres: gripper parts higher than this cast no shadow on the table


@dataclass
class FrameState:
    """What one rendered frame shows."""

    poses: np.ndarray  # (M, 4, 4) object poses
    deform: np.ndarray | None = None  # (M, 3, 3) linear map applied in each object's frame
    visible: np.ndarray | None = None  # (M,) bool
    T_world_ee: np.ndarray | None = None  # (4, 4) gripper TCP pose, None = no gripper
    gripper_width: float = GRIPPER_OPEN
    gain: float = 1.0  # global brightness (a VGM's lighting flicker)


@dataclass
class Layer:
    """A pre-rendered frame of the objects that stay still over a sequence."""

    rgb: np.ndarray  # (H*W, 3) uint8
    depth: np.ndarray  # (H*W,) float32
    mask: np.ndarray  # (H*W,) int32
    static_ids: frozenset[int]  # instance ids in the layer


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
        ((0.044, 0.044, 0.10), (0.0, 0.0, z0 - 0.12), (0.72, 0.73, 0.76)),
    ]


def gripper_boxes(T_world_ee: np.ndarray, width: float) -> list[tuple[np.ndarray, tuple[float, ...]]]:
    """(pose of the box's bottom centre, size) of each gripper box, for contact checks."""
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
        grain = np.sin(2 * np.pi * (x * 16.0 + 0.9 * np.sin(2 * np.pi * y * 1.3) + 0.25 * np.sin(2 * np.pi * y * 5.1)))
        speck = np.sin(2 * np.pi * (31.0 * x + 23.0 * y)) * np.sin(2 * np.pi * (17.0 * x - 37.0 * y))
        plank = np.abs(((x + 2.0) % 0.125) - 0.0625) > 0.0605
        albedo = TABLE_COLOR[None, :] * (1.0 + 0.045 * grain + 0.06 * speck)[:, None]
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
        self.table_lit_u8 = np.clip(np.round(albedo * lam * 255.0), 0, 255).astype(np.uint8)
        shade = AMBIENT + SHADOW_KEEP * DIFFUSE * LIGHT_DIR[2]
        self.table_shadow_u8 = np.clip(np.round(albedo * shade * 255.0), 0, 255).astype(np.uint8)

    def _meshes(self, world: WorldSpec) -> None:
        colors, mats = [], []
        self.obj_parts: list[list[tuple[np.ndarray, np.ndarray, int]]] = []
        for o in world.objects:
            parts = []
            for p in o.parts:
                V, F = geo.part_mesh(p.kind, p.size)
                parts.append((V + np.array(p.offset), F, len(colors)))
                colors.append(p.color)
                mats.append(_MATERIAL_CODE[p.material])
            self.obj_parts.append(parts)
        self.obj_V = self.obj_parts  # one entry per object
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
        """World vertices per part, with the part's instance id and colour index."""
        parts: list[tuple[np.ndarray, np.ndarray, int, int]] = []  # (V, F, instance id, colour index)
        frames = []
        for m in range(len(self.obj_V)):
            if st.visible is not None and not st.visible[m]:
                frames.append(None)
                continue
            A = np.eye(3) if st.deform is None else np.asarray(st.deform[m], dtype=np.float64)
            T = np.asarray(st.poses[m], dtype=np.float64)
            M = T[:3, :3] @ A
            for V, F, c in self.obj_parts[m]:
                parts.append((V @ M.T + T[:3, 3], F, m + 1, c))
            frames.append((T, A))
        if st.T_world_ee is not None:
            for k, (size, off, _) in enumerate(_gripper_parts(st.gripper_width)):
                V = geo.apply(st.T_world_ee, self.box_V * np.array(size) + np.array(off))
                parts.append((V, self.box_F, GRIPPER_ID, self.n_obj_parts + k))
        return parts, frames

    def _hull_mask(self, pts_list: list[np.ndarray], grow: int = 1) -> np.ndarray | None:
        """(H, W) uint8 mask of the union of the image convex hulls of each world point set."""
        out = np.zeros((self.H, self.W), dtype=np.uint8)
        for P in pts_list:
            pc = geo.apply(self.T_cam_world, P)
            if np.any(pc[:, 2] < 0.02):
                return None
            uv = np.stack([self.K[0, 0] * pc[:, 0] / pc[:, 2] + self.K[0, 2],
                           self.K[1, 1] * pc[:, 1] / pc[:, 2] + self.K[1, 2]], 1)
            hull = cv2.convexHull(np.round(uv * 16.0).astype(np.int32))
            cv2.fillConvexPoly(out, hull, 1, lineType=cv2.LINE_8, shift=4)
        return cv2.dilate(out, _KERNEL, iterations=grow)

    def render(self, st: FrameState, depth_only: bool = False, layer: "Layer | None" = None) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """(rgb (H,W,3) uint8 or None, depth (H,W) float32 metres (0 = nothing), mask (H,W) int32).

        The mask holds instance ids (0 = table/background, -1 = gripper). With a `layer` (the
        objects that never move in this sequence, rendered once by `static_layer`), only the pixels
        that the moving objects, the gripper or their shadow volumes can reach are cast again.
        """
        H, W = self.H, self.W
        parts, frames = self._assemble(st)
        if layer is None:
            depth = self.table_depth.copy()
            mask = np.zeros(H * W, dtype=np.int32)
            rgb = None if depth_only else self.table_lit_u8.copy()
            cover = self._hull_mask([P for P, _, _, _ in parts]) if parts else None
            idx = np.arange(H * W) if cover is None else np.flatnonzero(cover)
        else:
            depth, mask = layer.depth.copy(), layer.mask.copy()
            rgb = None if depth_only else layer.rgb.copy()
            moving = [np.concatenate([P, _shadow_points(P)]) for P, _, i, _ in parts if i not in layer.static_ids]
            # Grown by a further 2 px so that it contains every rasterised shadow and hull edge.
            cover = self._hull_mask(moving, grow=3) if moving else np.zeros((H, W), dtype=np.uint8)
            idx = np.arange(H * W) if cover is None else np.flatnonzero(cover)
            depth[idx] = self.table_depth[idx]
            mask[idx] = 0
            if rgb is not None:
                rgb[idx] = self.table_lit_u8[idx]
        if parts and len(idx):
            sizes = [len(P) for P, _, _, _ in parts]
            offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
            V = np.concatenate([P for P, _, _, _ in parts]).astype(np.float32)
            F = np.concatenate([F + o for (_, F, _, _), o in zip(parts, offsets)]).astype(np.uint32)
            tri_inst = np.concatenate([np.full(len(F), i, dtype=np.int32) for _, F, i, _ in parts])
            tri_col = np.concatenate([np.full(len(F), c) for _, F, _, c in parts])
            # A gripper high above the table (out of view) casts no shadow into the view.
            casts = [i != GRIPPER_ID or P[:, 2].min() < GRIPPER_SHADOW_BELOW for P, _, i, _ in parts]
            tri_casts = np.concatenate([np.full(len(F), c) for (_, F, _, _), c in zip(parts, casts)])
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3c.Tensor(V), o3c.Tensor(F))
            ans = scene.cast_rays(o3c.Tensor(self.rays[idx]))
            t = ans["t_hit"].numpy().astype(np.float64)
            hit = np.isfinite(t) & (t < self.table_t[idx])
            hi = idx[hit]
            pid = ans["primitive_ids"].numpy()[hit].astype(np.int64)
            depth[hi] = t[hit]
            mask[hi] = tri_inst[pid]
            if not depth_only:
                shadow = self._hull_mask([_shadow_points(P) for (P, _, _, _), c in zip(parts, casts) if c])
                if shadow is not None:
                    if layer is None:
                        sh = shadow.reshape(-1).astype(bool)
                    else:  # outside the moving cover the layer already has the static shadows
                        sh = np.zeros(H * W, dtype=bool)
                        sh[idx] = shadow.reshape(-1)[idx].astype(bool)
                    sh[hi] = False
                    rgb[sh] = self.table_shadow_u8[sh]
                if len(hi):
                    col = self._shade(scene, hi, t[hit], ans["primitive_normals"].numpy()[hit], tri_inst[pid],
                                      tri_col[pid], frames, tri_casts)
                    rgb[hi] = np.clip(np.round(col * 255.0), 0, 255).astype(np.uint8)
        depth = depth.reshape(H, W)
        mask = mask.reshape(H, W)
        if depth_only:
            return None, depth, mask
        rgb = rgb.reshape(H, W, 3)
        if st.gain != 1.0:
            lut = np.clip(np.round(np.arange(256) * st.gain), 0, 255).astype(np.uint8)
            rgb = cv2.LUT(rgb, lut)
        return rgb, depth, mask

    def static_layer(self, st: FrameState, static: np.ndarray) -> "Layer":
        """Render only the objects flagged in `static` (M,) bool, without gripper, for `render(layer=...)`."""
        vis = np.asarray(static, dtype=bool) & (np.ones(len(static), bool) if st.visible is None else st.visible)
        only = FrameState(poses=st.poses, deform=st.deform, visible=vis, T_world_ee=None, gain=1.0)
        rgb, depth, mask = self.render(only)
        ids = frozenset(int(m) + 1 for m in np.flatnonzero(static))
        return Layer(rgb=rgb.reshape(-1, 3).copy(), depth=depth.reshape(-1).copy(), mask=mask.reshape(-1).copy(),
                     static_ids=ids)

    def _shade(self, scene, hi, t, normals, pinst, pcol, frames, tri_casts) -> np.ndarray:
        d = self.dirs[hi]
        P = self.origin + t[:, None] * d
        nh = normals.astype(np.float64)
        flip = np.einsum("ij,ij->i", nh, d) > 0
        nh[flip] *= -1.0
        srays = np.concatenate([P + nh * 2e-4, np.broadcast_to(LIGHT_DIR, P.shape)], 1).astype(np.float32)
        sh = scene.cast_rays(o3c.Tensor(srays))
        shadowed = np.isfinite(sh["t_hit"].numpy())
        shadowed[shadowed] = tri_casts[sh["primitive_ids"].numpy()[shadowed].astype(np.int64)]
        base = self.part_color[pcol]
        mat = self.part_mat[pcol]
        # Texture from the hit point in the object's own frame, so that it moves with the object.
        tex = np.ones(len(P))
        for m in np.unique(pinst):
            if m <= 0 or frames[m - 1] is None:
                continue
            T, A = frames[m - 1]
            sel = pinst == m
            loc = (P[sel] - T[:3, 3]) @ T[:3, :3]
            if not np.allclose(A, np.eye(3)):
                loc = np.linalg.solve(A, loc.T).T
            tex[sel] = 1.0 + self.mat_tex[mat[sel]] * _pattern(loc, mat[sel] == _MATERIAL_CODE["wood"], m)
        ndl = np.maximum(nh @ LIGHT_DIR, 0.0)
        lit = AMBIENT + DIFFUSE * ndl * np.where(shadowed, SHADOW_KEEP, 1.0)
        view = -d / np.linalg.norm(d, axis=1, keepdims=True)
        half = view + LIGHT_DIR
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        spec = self.mat_spec[mat] * np.maximum(np.einsum("ij,ij->i", nh, half), 0.0) ** self.mat_shin[mat]
        spec = np.where(shadowed, 0.0, spec)
        return base * (tex * lit)[:, None] + spec[:, None]


_KERNEL = np.ones((3, 3), dtype=np.uint8)


def _shadow_points(P: np.ndarray) -> np.ndarray:
    """Points projected along the light onto the table plane (their shadow's outline)."""
    return P - LIGHT_DIR[None, :] * (np.maximum(P[:, 2], 0.0) / LIGHT_DIR[2])[:, None]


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


def observe(world: WorldSpec) -> Observation:
    """The initial RGB-D observation of `world`: frame 0 with depth, instance masks and names."""
    rgb, depth, mask = render(world, world.initial_poses())
    masks = np.where(mask > 0, mask, 0).astype(np.int32)
    names = {o.instance_id: o.name for o in world.objects}
    if "target_xy" in world.params:
        # The painted target mark is not an object but a place the instruction names: it gets the
        # next instance id and its own mask (its visible table pixels), so keypoints land on it.
        iid = len(world.objects) + 1
        masks[target_mask(world) & (masks == 0)] = iid
        names[iid] = TARGET_NAME
    return Observation(
        rgb=rgb, depth=depth, camera=world.camera, instruction=world.instruction,
        instance_masks=masks, instance_names=names,
        backend="embedded:sim-tabletop", task=world.task,
    )


def target_mask(world: WorldSpec) -> np.ndarray:
    """(H, W) bool: the pixels whose ray meets the table inside the painted target mark (ring outer edge)."""
    r = renderer_for(world)
    tx, ty = world.params["target_xy"]
    R = world.params.get("target_radius", 0.03) + 0.0035
    p = r.origin + np.where(np.isfinite(r.table_t), r.table_t, 0.0)[:, None] * r.dirs
    inside = np.isfinite(r.table_t) & (np.hypot(p[:, 0] - tx, p[:, 1] - ty) <= R)
    return inside.reshape(r.H, r.W)
