"""Joint selection (Eq. 5): rank by s_vis, lift one by one, accept the first with cost <= eps.

Every rollout gets a `Decision` whose reason says, in words and numbers, why it was accepted,
rejected or never lifted, so that the UI can answer "why was this rollout rejected?" directly.
"""

from __future__ import annotations

import warnings
from typing import Callable

import numpy as np

from pipeline.core.context import Cancelled, StageContext
from pipeline.core.types import Decision, Diagnostics, Plausibility, RolloutCost, Selection

LiftAndCost = Callable[[int], RolloutCost]


def format_runs(timesteps, dash: str = "-", empty: str = "") -> str:
    """(3, 5, 6, 7, 31) -> "3, 5-7, 31" (runs of consecutive integers joined by `dash`)."""
    ts = sorted({int(t) for t in timesteps})
    if not ts:
        return empty
    runs: list[str] = []
    start = prev = ts[0]
    for t in ts[1:] + [None]:  # type: ignore[list-item]
        if t is not None and t == prev + 1:
            prev = t
            continue
        runs.append(f"{start}" if start == prev else f"{start}{dash}{prev}")
        if t is not None:
            start = prev = t
    return ", ".join(runs)


def compress_timesteps(timesteps: tuple[int, ...] | list[int] | np.ndarray) -> str:
    """(3, 5, 6, 7, 31) -> "t=3, 5-7, 31"; "" when empty."""
    runs = format_runs(timesteps)
    return "t=" + runs if runs else ""


def _is_error(cost: RolloutCost) -> bool:
    return bool(cost.errors) or not np.isfinite(cost.total)


def describe_cost(cost: RolloutCost, eps: float) -> str:
    """The spatial cost in words: errors first, then every violated constraint, worst first."""
    parts: list[str] = []
    if cost.errors:
        errs = "; ".join(f"{name}: {msg}" for name, msg in sorted(cost.errors.items()))
        parts.append(f"constraint error ({errs})")
    violations = sorted(cost.violations, key=lambda v: -v.cost)
    for v in violations:
        if not v.timesteps:
            continue
        parts.append(
            f"{v.constraint} violated at {compress_timesteps(v.timesteps)} by up to "
            f"{v.max_value:.4f} m (cost {v.cost:.3g})"
        )
    cmp = "<=" if cost.total <= eps else ">"
    head = f"cost {cost.total:.3g} {cmp} eps {eps:.3g}"
    return head + (": " + "; ".join(parts) if parts else "")


def _diagnostic_failures(d: Diagnostics, first_frame_max: float, camera_motion_max_px: float) -> list[str]:
    out = []
    if d.first_frame_error > first_frame_max:
        out.append(f"first-frame error {d.first_frame_error:.3f} > limit {first_frame_max:.3f}")
    if d.camera_motion_max_px > camera_motion_max_px:
        out.append(f"camera motion {d.camera_motion_max_px:.1f} px > limit {camera_motion_max_px:.1f} px")
    return out


def select(
    plaus: Plausibility,
    lift_and_cost: LiftAndCost,
    eps: float,
    *,
    lift_all: bool = False,
    fallback: str = "none",
    diagnostics: dict[int, Diagnostics] | None = None,
    use_diagnostics: bool = False,
    first_frame_max: float = 0.08,
    camera_motion_max_px: float = 6.0,
    ctx: StageContext | None = None,
) -> tuple[Selection, dict[int, RolloutCost]]:
    """Eq. 5: j* = min{ j : s_spatial(V_(j)) <= eps } over rollouts ranked by s_vis ascending.

    Args:
        plaus: s_vis of every rollout (lower is more plausible); ties rank by index.
        lift_and_cost: rollout index -> its spatial cost; tracks and lifts it (the expensive part),
            called only for the rollouts that need it, in rank order.
        eps: the acceptance threshold on the spatial cost.
        lift_all: keep lifting after the first acceptance (costs for every rollout).
        fallback: "none" (no acceptance -> accepted None) or "min-cost" (take the cheapest lifted).
        diagnostics: per-rollout first-frame / camera-motion diagnostics.
        use_diagnostics: also reject rollouts over the diagnostic limits (not lifted then, unless
            lift_all).
        first_frame_max, camera_motion_max_px: the diagnostic limits.
        ctx: progress per lifted rollout, and cancellation.

    Returns:
        The selection (one decision per rollout in rank order) and the costs of the lifted rollouts.
    """
    ctx = ctx or StageContext()
    s_vis = np.asarray(plaus.s_vis, dtype=np.float64)
    if s_vis.ndim != 1 or s_vis.size == 0:
        raise ValueError(f"Shape of plaus.s_vis should be (N,) with N >= 1, got {s_vis.shape}.")
    if fallback not in ("none", "min-cost"):
        raise ValueError(f"fallback: expected 'none' or 'min-cost', got {fallback!r}")
    if not eps >= 0.0:
        raise ValueError(f"eps must be >= 0, got {eps}")
    n = s_vis.size
    order = tuple(int(i) for i in np.argsort(s_vis, kind="stable"))
    rank_of = {i: r for r, i in enumerate(order)}
    diagnostics = diagnostics or {}

    costs: dict[int, RolloutCost] = {}
    reasons: dict[int, str] = {}
    status: dict[int, str] = {}
    diag_failed: set[int] = set()
    lifted_order: list[int] = []
    accepted: int | None = None

    for rank, i in enumerate(order):
        if accepted is not None and not lift_all:
            break
        ctx.check()
        fails: list[str] = []
        diag_note = ""
        if use_diagnostics:
            d = diagnostics.get(i)
            if d is None:
                diag_note = "; no diagnostics for this rollout, limits not checked"
            else:
                fails = _diagnostic_failures(d, first_frame_max, camera_motion_max_px)
        if fails:
            diag_failed.add(i)
            if not lift_all:
                status[i] = "rejected"
                reasons[i] = "rejected by diagnostics: " + "; ".join(fails) + "; not lifted"
                continue
        try:
            cost = lift_and_cost(i)
        except Cancelled:
            raise
        except Exception as exc:  # a broken rollout must not stop the selection
            cost = RolloutCost(
                rollout=i,
                total=float("inf"),
                per_constraint={},
                values=np.zeros((0, 0)),
                violations=(),
                errors={"lifting": f"{type(exc).__name__}: {exc}"},
            )
        costs[i] = cost
        lifted_order.append(i)
        ctx.progress(
            len(lifted_order) / n, f"lifted rollout {i} (rank {rank}): cost {cost.total:.3g} vs eps {eps:.3g}"
        )
        text = describe_cost(cost, eps)
        if _is_error(cost):
            status[i] = "rejected"
            reasons[i] = "rejected: " + text
        elif fails:
            status[i] = "rejected"
            reasons[i] = "rejected by diagnostics: " + "; ".join(fails) + f" ({text})"
        elif cost.total <= eps and accepted is None:
            accepted = i
            status[i] = "accepted"
            reasons[i] = f"accepted: the most plausible rollout within eps (rank {rank}, s_vis={s_vis[i]:.4g}); {text}{diag_note}"
        elif cost.total <= eps:
            status[i] = "rejected"
            reasons[i] = (
                f"within eps ({text}) but ranked {rank} (s_vis={s_vis[i]:.4g}) below the accepted rollout "
                f"{accepted} (rank {rank_of[accepted]}); lifted only because lift_all is on"
            )
        else:
            status[i] = "rejected"
            reasons[i] = "rejected: " + text + diag_note

    if accepted is None and fallback == "min-cost":
        pool = [i for i in lifted_order if not _is_error(costs[i]) and not (use_diagnostics and i in diag_failed)]
        if pool:
            best = min(pool, key=lambda i: (costs[i].total, rank_of[i]))
            accepted = best
            status[best] = "fallback"
            reasons[best] = (
                f"fallback min-cost: no rollout met eps {eps:.3g}, so the cheapest lifted rollout "
                f"(of {len(pool)}) was taken; {describe_cost(costs[best], eps)}"
            )

    decisions = []
    for rank, i in enumerate(order):
        if i not in status:
            status[i] = "not-lifted"
            if accepted is not None:
                reasons[i] = (
                    f"ranked {rank} (s_vis={s_vis[i]:.4g}) below the accepted rollout {accepted} "
                    f"(rank {rank_of[accepted]}); never lifted"
                )
            else:
                reasons[i] = f"ranked {rank} (s_vis={s_vis[i]:.4g}); never lifted"
        c = costs.get(i)
        decisions.append(
            Decision(
                rollout=i,
                rank=rank,
                s_vis=float(s_vis[i]),
                lifted=c is not None,
                cost=None if c is None else float(c.total),
                status=status[i],
                reason=reasons[i],
            )
        )
    selection = Selection(
        accepted=accepted,
        decisions=tuple(decisions),
        eps=float(eps),
        order=order,
        lifted_order=tuple(lifted_order),
        fallback=fallback,
        use_diagnostics=use_diagnostics,
    )
    return selection, costs


def rollout_end_effector(
    track3d_xyz: np.ndarray,
    grasp_keypoint: int | None,
    moving_hint: np.ndarray | None = None,
    *,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """The stand-in for `end_effector` when scoring a video: there is no robot in a generated video.

    Args:
        track3d_xyz: (T, K, 3) lifted keypoints.
        grasp_keypoint: the program's grasp keypoint; its track is the end effector when given.
        moving_hint: (K,) int instance id of each keypoint; without a grasp keypoint the end
            effector is the centroid of the keypoints of the object whose centroid moves most from
            frame 0. None treats all keypoints as one object.
        valid: optional (T, K) bool; invalid points are left out of centroids.

    Returns:
        (T, 3) end-effector positions (nan where nothing valid was left).
    """
    xyz = np.asarray(track3d_xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"Shape of track3d_xyz should be (T, K, 3), got {xyz.shape}.")
    T, K, _ = xyz.shape
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != (T, K):
            raise ValueError(f"Shape of valid should be (T, K) = ({T}, {K}), got {valid.shape}.")
        xyz = np.where(valid[..., None], xyz, np.nan)
    if grasp_keypoint is not None:
        if not 0 <= int(grasp_keypoint) < K:
            raise ValueError(f"grasp_keypoint {grasp_keypoint} is out of range for K = {K} keypoints.")
        return xyz[:, int(grasp_keypoint)].copy()
    ids = np.zeros(K, dtype=int) if moving_hint is None else np.asarray(moving_hint).astype(int)
    if ids.shape != (K,):
        raise ValueError(f"Shape of moving_hint should be (K,) = ({K},), got {ids.shape}.")
    best, best_motion = None, -1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-nan frames give nan, on purpose
        for obj in np.unique(ids):
            cen = np.nanmean(xyz[:, ids == obj], axis=1)  # (T,3)
            motion = np.nanmax(np.linalg.norm(cen - cen[0], axis=-1)) if np.isfinite(cen[0]).all() else np.nan
            motion = float(motion) if np.isfinite(motion) else -np.inf
            if best is None or motion > best_motion:
                best, best_motion = cen, motion
    return best  # type: ignore[return-value]
