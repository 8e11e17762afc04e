"""The embedded grasp backend: the gripper pose T_world_grasp on the target object's point cloud.

It is an analytic antipodal sampler (numpy + scipy): PCA normals from a kNN
tree, point pairs within the gripper's opening whose contact normals both lie inside the friction
cone around the closing axis, scored and ranked. A learned detector (AnyGrasp, Contact-GraspNet)
plugs in behind the same `GraspBackend` protocol.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline.core.context import StageContext
from pipeline.core.geometry import make_pose
from pipeline.core.types import Grasp
from pipeline.grasp.base import GraspError


@dataclass(frozen=True)
class AntipodalConfig:
    """The antipodal sampler's gripper, friction cone and sampling."""

    max_width: float = 0.08  # gripper opening, metres
    min_width: float = 0.005  # closer contacts are one surface, not two
    mu: float = 0.5  # friction coefficient; the cone half-angle is arctan(mu)
    samples: int = 400  # anchor points tried as the first contact
    max_points: int = 4000  # the cloud is subsampled to at most this many points
    knn: int = 16  # neighbours for the PCA normals
    seed: int = 0
    prefer_top_down: bool = True  # score approach along -world z
    complete_symmetric: bool = True  # add the unseen back by symmetry before sampling (one view)
    finger_half_width: float = 0.011  # the fingers sweep a slab this far either side of the closing line ...
    finger_reach: float = 0.052  # ... from this far up the approach axis (the fingers' length) ...
    finger_tip: float = 0.006  # ... to this far past the TCP
    span_slack: float = 0.01  # a pair is refused when the seen points in that slab span more than its
    # width + this along the closing axis: the symmetric completion invents faces on an object that is
    # not symmetric (a hammer), and the fingers would close on the whole object there, not on the pair


# Weights of the grasp score (they sum to 1, so quality is in [0, 1]).
_W_ANTIPODAL, _W_CENTRE, _W_APPROACH, _W_MARGIN = 0.4, 0.25, 0.25, 0.1


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """(P, 3) -> (P, 3) unit PCA normals, oriented away from the cloud's centroid."""
    P = np.asarray(points, dtype=np.float64)
    k = int(min(max(k, 3), len(P)))
    _, idx = cKDTree(P).query(P, k=k)
    nb = P[idx] - P[idx].mean(axis=1, keepdims=True)  # (P,k,3)
    cov = np.einsum("pki,pkj->pij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]  # the smallest-eigenvalue direction
    out = P - P.mean(axis=0)
    return np.where((np.sum(n * out, axis=1) < 0)[:, None], -n, n)


def _grasp_frame(x: np.ndarray) -> np.ndarray:
    """Closing axis x (3,) -> rotation with z the approach: -world z made orthogonal to x."""
    down = np.array([0.0, 0.0, -1.0])
    z = down - (down @ x) * x
    if np.linalg.norm(z) < 1e-6:  # closing axis vertical: approach sideways along world y
        z = np.array([0.0, 1.0, 0.0]) - x[1] * x
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def complete_by_symmetry(points: np.ndarray, top_band: float = 0.01) -> np.ndarray:
    """Add the unseen back of an object seen from one side, by point reflection about its axis.

    A single camera sees at most the top and two or three sides of an object on a table, so the
    faces an antipodal grasp closes on are rarely both observed (the paper fuses a reconstructed
    object model for the same reason). The embedded stand-in assumes the object is symmetric about
    a vertical axis through the centre of its top face (boxes, cylinders, lids, cups): every seen
    point (x, y, z) gets a partner (2 cx - x, 2 cy - y, z). The top face is seen whole from above,
    so its centre is a fair estimate of the axis. Returns the seen points followed by the partners.
    """
    P = np.asarray(points, dtype=np.float64)
    if len(P) < 8:
        return P
    top = P[P[:, 2] >= P[:, 2].max() - top_band]
    if len(top) < 4:
        top = P
    c = 0.5 * (top[:, :2].min(axis=0) + top[:, :2].max(axis=0))
    (cx, cy), _, _ = cv2.minAreaRect(top[:, :2].astype(np.float32))
    c = np.array([cx, cy], dtype=np.float64) if np.isfinite([cx, cy]).all() else c
    mirrored = P.copy()
    mirrored[:, :2] = 2.0 * c - P[:, :2]
    return np.concatenate([P, mirrored])


class AntipodalGrasp:
    """The embedded antipodal sampler (deterministic with `config.seed`).

    With `config.complete_symmetric` (the default) the object's points are first completed by
    `complete_by_symmetry`, since one view rarely shows two opposite faces.
    """

    name = "embedded:antipodal-sampler"

    def __init__(self, config: AntipodalConfig | None = None) -> None:
        self.config = config or AntipodalConfig()

    def grasp(
        self,
        points: np.ndarray,
        normals: np.ndarray | None,
        object_name: str,
        ctx: StageContext | None = None,
    ) -> Grasp:
        """Sample antipodal pairs on the object's points and return the best-scoring grasp.

        Pose: x = closing axis (contact 0 -> contact 1), z = approach (down into the object for a
        top-down grasp), y = z cross x, origin = the contacts' midpoint.
        """
        ctx = ctx or StageContext()
        cfg = self.config
        P = np.asarray(points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"Shape of points should be (P, 3), got {P.shape}.")
        P_all = P[np.isfinite(P).all(axis=1)]
        if len(P_all) < 8:
            raise GraspError(f"object {object_name!r}: only {len(P_all)} valid points; need at least 8")
        seen = P_all
        if cfg.complete_symmetric and normals is None:
            P_all = complete_by_symmetry(P_all)
        rng = np.random.default_rng(cfg.seed)
        if normals is not None:
            N = np.asarray(normals, dtype=np.float64)
            if N.shape != P.shape:
                raise ValueError(f"Shape of normals should equal points' {P.shape}, got {N.shape}.")
            N = N[np.isfinite(P).all(axis=1)]
            N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
        if len(P_all) > cfg.max_points:
            keep = np.sort(rng.choice(len(P_all), cfg.max_points, replace=False))
        else:
            keep = np.arange(len(P_all))
        P = P_all[keep]
        N = estimate_normals(P, cfg.knn) if normals is None else N[keep]
        ctx.progress(0.2, f"normals for {len(P)} points")

        centroid = P.mean(axis=0)
        extent = max(float(np.max(np.linalg.norm(P - centroid, axis=1))), 1e-6)
        cos_cone = float(np.cos(np.arctan(cfg.mu)))
        tree = cKDTree(P)
        anchors = rng.choice(len(P), min(cfg.samples, len(P)), replace=False)
        neighbours = tree.query_ball_point(P[anchors], r=cfg.max_width)
        ii = np.concatenate([np.full(len(nb), a) for a, nb in zip(anchors, neighbours)])
        jj = np.concatenate([np.asarray(nb, dtype=int) for nb in neighbours])
        d = P[jj] - P[ii]
        width = np.linalg.norm(d, axis=1)
        ok = width >= cfg.min_width
        ii, jj, d, width = ii[ok], jj[ok], d[ok], width[ok]
        u = d / width[:, None]
        a_i = -np.sum(N[ii] * u, axis=1)
        a_j = np.sum(N[jj] * u, axis=1)
        ok = (a_i > cos_cone) & (a_j > cos_cone)
        ii, jj, u, width = ii[ok], jj[ok], u[ok], width[ok]
        a = np.minimum(a_i[ok], a_j[ok])
        if len(ii) == 0:
            raise GraspError(
                f"object {object_name!r}: no antipodal pair within max_width={cfg.max_width:.3f} m and "
                f"friction mu={cfg.mu} among {len(P)} points; the object may be wider than the gripper "
                f"or too sparsely seen"
            )
        ctx.progress(0.7, f"{len(ii)} antipodal pairs")
        mid = 0.5 * (P[ii] + P[jj])
        s_anti = (a - cos_cone) / (1.0 - cos_cone)
        s_centre = 1.0 - np.minimum(np.linalg.norm(mid - centroid, axis=1) / extent, 1.0)
        s_approach = 1.0 - np.abs(u[:, 2]) if cfg.prefer_top_down else np.ones(len(ii))
        s_margin = np.clip(1.0 - width / cfg.max_width, 0.0, 1.0)
        score = _W_ANTIPODAL * s_anti + _W_CENTRE * s_centre + _W_APPROACH * s_approach + _W_MARGIN * s_margin
        # Ties broken by the pair's indices so that the result never depends on sort stability.
        order = np.lexsort((jj, ii, -score))
        best = _first_closing_on_its_pair(order, mid, u, width, seen, cfg)
        if best is None:
            raise GraspError(
                f"object {object_name!r}: every antipodal pair closes on more of the seen object than its "
                f"own width (+{cfg.span_slack * 100:.0f} mm); no grasp within max_width={cfg.max_width:.3f} m")
        x = u[best]
        R = _grasp_frame(x)
        unique_pairs = np.unique(np.minimum(ii, jj) * len(P) + np.maximum(ii, jj)).size
        ctx.progress(1.0, f"best grasp width {width[best]:.3f} m, quality {score[best]:.2f}")
        return Grasp(
            T_world_grasp=make_pose(R, mid[best]),
            width=float(width[best]),
            quality=float(score[best]),
            object_name=object_name,
            contacts=np.stack([P[ii[best]], P[jj[best]]]),
            candidates=int(unique_pairs),
            backend=self.name,
        )


def _first_closing_on_its_pair(order: np.ndarray, mid: np.ndarray, u: np.ndarray, width: np.ndarray,
                               seen: np.ndarray, cfg: AntipodalConfig, batch: int = 64) -> int | None:
    """The best-ranked pair (of `order`) whose fingers would close on its own width of the seen object.

    Pair k's fingers sweep a slab around its closing axis u[k] through mid[k]: `cfg.finger_half_width`
    either side of it (along the grasp frame's y) and from `cfg.finger_reach` up the approach axis to
    `cfg.finger_tip` past the TCP. The seen points in that slab span some length along u[k]; the
    fingers close on all of it, so a pair whose span exceeds width[k] + `cfg.span_slack` would not
    be held as sampled. Candidates are checked in score order, `batch` at a time.
    """
    for lo in range(0, len(order), batch):
        ks = order[lo:lo + batch]
        R = np.stack([_grasp_frame(x) for x in u[ks]])  # each candidate's frame, as the grasp will have it
        x, y, z = R[:, :, 0], R[:, :, 1], R[:, :, 2]
        rel = seen[None, :, :] - mid[ks, None, :]  # (B, P, 3)
        a = np.einsum("bpk,bk->bp", rel, x)
        b = np.einsum("bpk,bk->bp", rel, y)
        c = np.einsum("bpk,bk->bp", rel, z)
        inside = (np.abs(b) <= cfg.finger_half_width) & (c >= -cfg.finger_reach) & (c <= cfg.finger_tip)
        lo_a = np.where(inside, a, np.inf).min(axis=1)
        hi_a = np.where(inside, a, -np.inf).max(axis=1)
        span = np.where(inside.any(axis=1), hi_a - lo_a, 0.0)
        ok = np.flatnonzero(span <= width[ks] + cfg.span_slack)
        if ok.size:
            return int(ks[ok[0]])
    return None
