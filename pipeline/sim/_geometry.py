"""Primitive geometry of the tabletop: poses, triangle meshes, point samples, containment.

Three primitives make every object: ``box`` (size sx, sy, sz), ``cylinder`` (radius, height) and
``tube`` (outer radius, inner radius, height, floor thickness: a cup or bowl open at the top). Each
part's frame has its origin at the centre of its bottom face, z up.
"""

from __future__ import annotations

import numpy as np

SEGMENTS = 40  # facets around a cylinder


# ----------------------------------------------------------------------------------------------
# Poses
# ----------------------------------------------------------------------------------------------


def rot_z(angle: float) -> np.ndarray:
    """(3, 3) rotation about z by `angle` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation about the unit vector `axis` by `angle` radians (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def pose(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) pose from a rotation and a translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def inv_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) pose."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) pose to (N, 3) points."""
    return pts @ T[:3, :3].T + T[:3, 3]


def tilt_deg(T: np.ndarray) -> float:
    """Angle between the pose's z axis and the world z axis, degrees."""
    return float(np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0))))


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the relative rotation between two (3, 3) rotations, degrees."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# ----------------------------------------------------------------------------------------------
# Meshes (part frame)
# ----------------------------------------------------------------------------------------------


def box_mesh(size: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) triangles of a box with its bottom face centred at the origin."""
    sx, sy, sz = size
    x, y = sx / 2.0, sy / 2.0
    V = np.array(
        [[-x, -y, 0], [x, -y, 0], [x, y, 0], [-x, y, 0], [-x, -y, sz], [x, -y, sz], [x, y, sz], [-x, y, sz]],
        dtype=np.float64,
    )
    F = np.array(
        [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
         [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
        dtype=np.int64,
    )
    return V, F


def _ring(r: float, z: float, n: int) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([r * np.cos(a), r * np.sin(a), np.full(n, z)], axis=1)


def _band(i0: int, i1: int, n: int) -> np.ndarray:
    """Quads between two rings of n vertices starting at indices i0 and i1."""
    k = np.arange(n)
    k1 = (k + 1) % n
    return np.concatenate([np.stack([i0 + k, i0 + k1, i1 + k1], 1), np.stack([i0 + k, i1 + k1, i1 + k], 1)])


def _disc(centre: int, i0: int, n: int) -> np.ndarray:
    k = np.arange(n)
    return np.stack([np.full(n, centre), i0 + k, i0 + (k + 1) % n], 1)


def cylinder_mesh(radius: float, height: float, n: int = SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder along z from 0 to `height`."""
    V = np.concatenate([_ring(radius, 0.0, n), _ring(radius, height, n), [[0, 0, 0], [0, 0, height]]])
    F = np.concatenate([_band(0, n, n), _disc(2 * n, 0, n), _disc(2 * n + 1, n, n)])
    return V, F


def tube_mesh(r_out: float, r_in: float, height: float, floor: float, n: int = SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """A cup: outer wall, rim, inner wall, inner floor at `floor`, outer bottom; open at the top."""
    V = np.concatenate([
        _ring(r_out, 0.0, n), _ring(r_out, height, n), _ring(r_in, height, n), _ring(r_in, floor, n),
        [[0, 0, 0], [0, 0, floor]],
    ])
    F = np.concatenate([
        _band(0, n, n), _band(n, 2 * n, n), _band(2 * n, 3 * n, n),
        _disc(4 * n, 0, n), _disc(4 * n + 1, 3 * n, n),
    ])
    return V, F


def part_mesh(kind: str, size: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Mesh of one primitive in its part frame."""
    if kind == "box":
        return box_mesh(size)
    if kind == "cylinder":
        return cylinder_mesh(size[0], size[1])
    if kind == "tube":
        return tube_mesh(*size)
    raise ValueError(f"unknown primitive kind {kind!r}; expected box, cylinder or tube")


def part_top(kind: str, size: tuple[float, ...]) -> float:
    """Height of the part's top above its bottom."""
    return float(size[2] if kind == "box" else size[1] if kind == "cylinder" else size[2])


def part_samples(kind: str, size: tuple[float, ...], spacing: float = 0.008) -> np.ndarray:
    """(N, 3) points on the part's outer surface, about `spacing` apart (deterministic)."""
    if kind == "box":
        sx, sy, sz = size
        nx, ny, nz = (max(2, int(np.ceil(s / spacing)) + 1) for s in (sx, sy, sz))
        gx, gy, gz = np.linspace(-sx / 2, sx / 2, nx), np.linspace(-sy / 2, sy / 2, ny), np.linspace(0, sz, nz)
        pts = []
        for X, Y in [np.meshgrid(gx, gy)]:
            pts += [np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1), np.stack([X.ravel(), Y.ravel(), np.full(X.size, sz)], 1)]
        for X, Z in [np.meshgrid(gx, gz)]:
            pts += [np.stack([X.ravel(), np.full(X.size, -sy / 2), Z.ravel()], 1), np.stack([X.ravel(), np.full(X.size, sy / 2), Z.ravel()], 1)]
        for Y, Z in [np.meshgrid(gy, gz)]:
            pts += [np.stack([np.full(Y.size, -sx / 2), Y.ravel(), Z.ravel()], 1), np.stack([np.full(Y.size, sx / 2), Y.ravel(), Z.ravel()], 1)]
        return np.unique(np.round(np.concatenate(pts), 9), axis=0)
    r, h = (size[0], size[1]) if kind == "cylinder" else (size[0], size[2])
    na = max(8, int(np.ceil(2 * np.pi * r / spacing)))
    nz = max(2, int(np.ceil(h / spacing)) + 1)
    pts = [_ring(r, z, na) for z in np.linspace(0.0, h, nz)]
    for rr in np.linspace(0.0, r, max(2, int(np.ceil(r / spacing)) + 1))[:-1]:
        m = max(1, int(np.ceil(2 * np.pi * rr / spacing)))
        pts.append(_ring(rr, 0.0, m))
        if kind == "cylinder":
            pts.append(_ring(rr, h, m))
    return np.concatenate(pts)


# ----------------------------------------------------------------------------------------------
# Containment and ray-line spans (part frame)
# ----------------------------------------------------------------------------------------------


def penetration(kind: str, size: tuple[float, ...], p: np.ndarray, solid_tube: bool = False) -> np.ndarray:
    """(N,) depth of each point inside the part (distance to its nearest face); <= 0 outside.

    A tube counts its wall and floor as solid and its cavity as empty unless `solid_tube`.
    """
    p = np.atleast_2d(p)
    if kind == "box":
        sx, sy, sz = size
        return np.minimum.reduce([sx / 2 - np.abs(p[:, 0]), sy / 2 - np.abs(p[:, 1]), p[:, 2], sz - p[:, 2]])
    rho = np.hypot(p[:, 0], p[:, 1])
    if kind == "cylinder" or solid_tube:
        r, h = (size[0], size[1]) if kind == "cylinder" else (size[0], size[2])
        return np.minimum.reduce([r - rho, p[:, 2], h - p[:, 2]])
    r_out, r_in, h, floor = size
    wall = np.minimum.reduce([r_out - rho, rho - r_in, p[:, 2], h - p[:, 2]])
    base = np.minimum.reduce([r_out - rho, p[:, 2], floor - p[:, 2]])
    return np.maximum(wall, base)


def line_span(kind: str, size: tuple[float, ...], o: np.ndarray, d: np.ndarray) -> tuple[float, float] | None:
    """Parameter interval [s0, s1] where the line o + s d (unit d) crosses the part, as a solid."""
    lo, hi = -np.inf, np.inf
    if kind == "box":
        bmin = np.array([-size[0] / 2, -size[1] / 2, 0.0])
        bmax = np.array([size[0] / 2, size[1] / 2, size[2]])
        for k in range(3):
            if abs(d[k]) < 1e-12:
                if o[k] < bmin[k] or o[k] > bmax[k]:
                    return None
                continue
            a, b = (bmin[k] - o[k]) / d[k], (bmax[k] - o[k]) / d[k]
            lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
        return (lo, hi) if lo <= hi else None
    r, h = (size[0], size[1]) if kind == "cylinder" else (size[0], size[2])
    if abs(d[2]) < 1e-12:
        if o[2] < 0.0 or o[2] > h:
            return None
    else:
        a, b = (0.0 - o[2]) / d[2], (h - o[2]) / d[2]
        lo, hi = min(a, b), max(a, b)
    A = d[0] ** 2 + d[1] ** 2
    B = 2.0 * (o[0] * d[0] + o[1] * d[1])
    C = o[0] ** 2 + o[1] ** 2 - r * r
    if A < 1e-12:
        if C > 0.0:
            return None
    else:
        disc = B * B - 4 * A * C
        if disc < 0.0:
            return None
        q = np.sqrt(disc)
        lo, hi = max(lo, (-B - q) / (2 * A)), min(hi, (-B + q) / (2 * A))
    return (float(lo), float(hi)) if lo <= hi else None


def exit_distance_box(size: tuple[float, ...], p: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(N,) distance from points inside a box along direction -d (unit) to the box surface."""
    bmin = np.array([-size[0] / 2, -size[1] / 2, 0.0])
    bmax = np.array([size[0] / 2, size[1] / 2, size[2]])
    back = -np.asarray(d, dtype=np.float64)
    t = np.full(len(p), np.inf)
    for k in range(3):
        if abs(back[k]) < 1e-12:
            continue
        bound = bmax[k] if back[k] > 0 else bmin[k]
        t = np.minimum(t, (bound - p[:, k]) / back[k])
    return np.maximum(t, 0.0)
