"""The Eq. 6 objective in normalised variables, and the evaluator it calls.

Variables: per timestep t, xi_t = (p_t, r_t) with p_t the gripper position (metres, world) and r_t a
rotation vector (rad) relative to xi0_t's orientation, applied in the world frame:
R_t = Exp(r_t) @ R0_t. The solvers see them normalised to [0, 1]: the position by the workspace box
of `OptimizeConfig`, the rotation by +-pi (r = 0 maps to 0.5).

Objective:  sum_c sum_{t in scope(c)} max(0, c(ee_t, k_t))^2
            + lam * sum_t (||p_t - p0_t||^2 + w_rot ||r_t||^2)

k_t: the grasped object's keypoints are fixed in the gripper frame, k_ee = inv(T_world_grasp) k_obs
with T_world_grasp = xi0_0 (the grasp pose at t = 0), and follow the gripper, k_t = T(xi_t) k_ee;
every other keypoint is where the scene puts it at t: the rollout's lifted track when xi0 was
retargeted from a rollout (the video's prediction of how the rest of the scene moves, e.g. a block
the hammer pushes), else where the observation put it. ee_t = p_t.

Every evaluation of constraint values is one call of the evaluator (the sandbox IPC, the expensive
unit), batched over all configurations that are needed at once.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from pipeline.core.config import OptimizeConfig
from pipeline.core.geometry import invert_pose, make_pose, rotvec_to_matrix, transform_points
from pipeline.core.types import Trajectory


class ConstraintEvaluator(Protocol):
    """Constraint values of a batch of configurations, e.g. `Sandbox.evaluator(program, grasped)`."""

    def __call__(self, ee: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """(ee (B,3), keypoints (B,K,3)) -> (B, C) float64 values; > 0 violated, nan where one failed."""
        ...


class Problem:
    """The Eq. 6 objective in normalised variables, with one evaluator call per batch of points."""

    def __init__(
        self,
        xi0: Trajectory,
        keypoints_xyz: np.ndarray,
        grasped: np.ndarray,
        evaluator: ConstraintEvaluator,
        mask: np.ndarray,
        config: OptimizeConfig,
        scene_xyz: np.ndarray | None = None,
    ) -> None:
        self.evaluator = evaluator
        self.mask = mask.astype(bool)
        self.lam = float(config.lam)
        self.w_rot = float(config.w_rot)
        self.h = float(config.fd_step)
        self.lo = np.asarray(config.workspace_min, dtype=np.float64)
        self.span = np.asarray(config.workspace_max, dtype=np.float64) - self.lo
        if np.any(self.span <= 0):
            raise ValueError(
                f"config.optimize.workspace_max must exceed workspace_min on every axis, got "
                f"{config.workspace_min} .. {config.workspace_max}"
            )
        self.rot_span = 2.0 * np.pi
        Ts = xi0.T_world_ee
        self.T = Ts.shape[0]
        self.R0 = Ts[:, :3, :3].copy()
        self.p0 = Ts[:, :3, 3].copy()
        self.T_world_grasp = Ts[0].copy()
        self.keypoints = np.asarray(keypoints_xyz, dtype=np.float64)
        self.grasped = np.asarray(grasped, dtype=bool)
        # (T, K, 3) where the keypoints that do not move with the gripper are at each timestep
        self.scene = None if scene_xyz is None else np.asarray(scene_xyz, dtype=np.float64)
        self.z0 = self.encode(self.p0, np.zeros_like(self.p0))
        self.k_ee = transform_points(invert_pose(self.T_world_grasp), self.keypoints[self.grasped])
        self.C = self.mask.shape[1]
        self.calls = 0
        self.configs = 0
        self.nan_seen: set[int] = set()

    # --- variables -------------------------------------------------------------------------

    def encode(self, p: np.ndarray, r: np.ndarray) -> np.ndarray:
        """(T,3) positions and (T,3) rotation vectors -> (T,6) normalised variables."""
        return np.concatenate([(p - self.lo) / self.span, r / self.rot_span + 0.5], axis=-1)

    def decode(self, z: np.ndarray, tidx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(B,6) normalised at timesteps tidx (default all T) -> ((B,3) positions m, (B,3) rotvecs rad).

        Written as an offset from xi0 (p = p0 + (z - z0) * span, the same affine map as
        lo + z * span) so that z = z0 gives xi0 bit for bit.
        """
        z0 = self.z0 if tidx is None else self.z0[tidx]
        p0 = self.p0 if tidx is None else self.p0[tidx]
        return p0 + (z[..., :3] - z0[..., :3]) * self.span, (z[..., 3:] - 0.5) * self.rot_span

    def poses(self, z: np.ndarray) -> np.ndarray:
        """(T,6) normalised -> (T,4,4) gripper poses."""
        p, r = self.decode(z)
        return make_pose(rotvec_to_matrix(r) @ self.R0, p)

    # --- evaluation --------------------------------------------------------------------------

    def hinge_costs(self, z: np.ndarray, tidx: np.ndarray) -> np.ndarray:
        """(B,6) normalised configs at timesteps tidx (B,) -> (B,C) in-scope squared hinges.

        One evaluator call. A nan value counts as 0 and its constraint is remembered in `nan_seen`.
        """
        p, r = self.decode(z, tidx)
        R = rotvec_to_matrix(r) @ self.R0[tidx]
        if self.scene is None:
            kp = np.broadcast_to(self.keypoints, (len(tidx),) + self.keypoints.shape).copy()
        else:
            kp = self.scene[tidx].copy()
        kp[:, self.grasped] = np.einsum("bij,gj->bgi", R, self.k_ee) + p[:, None, :]
        values = np.asarray(self.evaluator(p, kp), dtype=np.float64)
        self.calls += 1
        self.configs += len(tidx)
        if values.shape != (len(tidx), self.C):
            raise ValueError(
                f"evaluator returned shape {values.shape}; expected (B, C) = ({len(tidx)}, {self.C})"
            )
        bad = np.isnan(values) & self.mask[tidx]
        if bad.any():
            self.nan_seen.update(np.nonzero(bad.any(axis=0))[0].tolist())
        hinge = np.where(self.mask[tidx] & ~np.isnan(values), np.maximum(values, 0.0), 0.0)
        return hinge * hinge

    def fidelity(self, Z: np.ndarray) -> float:
        """The fidelity term sum_t ||p_t - p0_t||^2 + w_rot ||r_t||^2 of (T,6) normalised variables."""
        p, r = self.decode(Z)
        return float(np.sum((p - self.p0) ** 2) + self.w_rot * np.sum(r * r))

    def value_and_grad(self, Z: np.ndarray, free_t: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Objective, its gradient wrt the (T,6) variables and the per-constraint costs (C,).

        One evaluator call: the base configuration of every timestep in scope plus six forward
        perturbations of each free one (backward where a step would leave [0, 1]).
        """
        active = self.mask.any(axis=1)
        base_t = np.nonzero(active)[0]
        grad_t = base_t[np.isin(base_t, free_t)]
        nb, ng = len(base_t), len(grad_t)
        steps = np.where(Z[grad_t] + self.h > 1.0, -self.h, self.h)  # (ng,6)
        pert = np.repeat(Z[grad_t], 6, axis=0)
        pert[np.arange(6 * ng), np.tile(np.arange(6), ng)] += steps.ravel()
        batch = np.concatenate([Z[base_t], pert], axis=0)
        tidx = np.concatenate([base_t, np.repeat(grad_t, 6)])
        G = np.zeros_like(Z)
        per_c = np.zeros(self.C)
        if len(tidx):
            hinge = self.hinge_costs(batch, tidx)
            per_c = hinge[:nb].sum(axis=0)
            g_base = hinge[:nb].sum(axis=1)
            g_pert = hinge[nb:].sum(axis=1).reshape(ng, 6)
            pos_in_base = np.searchsorted(base_t, grad_t)
            G[grad_t] = (g_pert - g_base[pos_in_base, None]) / steps
        p, r = self.decode(Z)
        G[:, :3] += self.lam * 2.0 * (p - self.p0) * self.span
        G[:, 3:] += self.lam * self.w_rot * 2.0 * r * self.rot_span
        f = float(per_c.sum() + self.lam * self.fidelity(Z))
        return f, G, per_c

    def blocks_value_and_grad(
        self, X: np.ndarray, tb: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-timestep objective f_t (nb,), gradient (nb,6) and per-constraint costs (nb,C).

        X (nb,6) holds one normalised xi per timestep tb (nb,); one evaluator call of 7 * nb.
        """
        nb = len(tb)
        steps = np.where(X + self.h > 1.0, -self.h, self.h)
        pert = np.repeat(X, 6, axis=0)
        pert[np.arange(6 * nb), np.tile(np.arange(6), nb)] += steps.ravel()
        hinge = self.hinge_costs(np.concatenate([X, pert]), np.concatenate([tb, np.repeat(tb, 6)]))
        per_c = hinge[:nb]
        g_base = per_c.sum(axis=1)
        G = (hinge[nb:].sum(axis=1).reshape(nb, 6) - g_base[:, None]) / steps
        p, r = self.decode(X, tb)
        dp, rr = p - self.p0[tb], r
        G[:, :3] += self.lam * 2.0 * dp * self.span
        G[:, 3:] += self.lam * self.w_rot * 2.0 * rr * self.rot_span
        f = g_base + self.lam * (np.sum(dp * dp, axis=1) + self.w_rot * np.sum(rr * rr, axis=1))
        return f, G, per_c

    def value_only(self, Z: np.ndarray) -> float:
        """Objective with one evaluator call of every in-scope timestep (the baseline's unit)."""
        base_t = np.nonzero(self.mask.any(axis=1))[0]
        c = self.hinge_costs(Z[base_t], base_t).sum() if len(base_t) else 0.0
        return float(c + self.lam * self.fidelity(Z))


def check_inputs(
    xi0: Trajectory, keypoints_xyz: np.ndarray, grasped: np.ndarray, mask: np.ndarray, names: tuple[str, ...],
    scene_xyz: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate the shapes of `optimize`'s inputs; returns (keypoints (K,3), grasped (K,), mask (T,C))."""
    Ts = np.asarray(xi0.T_world_ee)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4) or Ts.shape[0] < 1:
        raise ValueError(f"Shape of xi0.T_world_ee should be (T, 4, 4), got {Ts.shape}.")
    T = Ts.shape[0]
    kp = np.asarray(keypoints_xyz, dtype=np.float64)
    if kp.ndim != 2 or kp.shape[1] != 3:
        raise ValueError(f"Shape of keypoints_xyz should be (K, 3), got {kp.shape}.")
    g = np.asarray(grasped)
    if g.shape != (kp.shape[0],) or g.dtype != bool:
        raise ValueError(f"grasped should be a ({kp.shape[0]},) bool array, got {g.shape} {g.dtype}.")
    m = np.asarray(mask)
    if m.ndim != 2 or m.shape[0] != T or m.dtype != bool:
        raise ValueError(f"mask should be a (T, C) = ({T}, C) bool array, got {m.shape} {m.dtype}.")
    if len(names) != m.shape[1]:
        raise ValueError(f"names has {len(names)} entries but mask has C = {m.shape[1]} columns.")
    if scene_xyz is not None:
        sc = np.asarray(scene_xyz)
        if sc.shape != (T, kp.shape[0], 3):
            raise ValueError(f"Shape of scene_xyz should be (T, K, 3) = ({T}, {kp.shape[0]}, 3), got {sc.shape}.")
        if not np.isfinite(sc[:, ~g]).all():
            raise ValueError("scene_xyz: the keypoints not on the grasped object should be finite at every timestep.")
    return kp, g, m
