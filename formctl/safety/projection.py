"""Kabsch projections that respect the safety barriers.

`SafeKabschProjection` is the paper's state projection (each robot moves a fraction alpha
toward its Kabsch-aligned slot after the dynamics step) with every robot's step shortened,
``p_i + beta_i alpha (s_i - p_i)`` with ``beta_i`` in [0, 1], so that no barrier of
`formctl.safety.barriers` is made negative (or, if a disturbance already made it negative,
more negative). Because every barrier is convex in the positions, its tangent is a lower bound,
so the limits below are sufficient, not approximate:

* obstacle and workspace barriers: ``beta_i <= h / (-grad h . d_i)`` when the step ``d_i`` lowers ``h``;
* robot pairs: each robot may spend half of ``h_ij`` (the two halves add up to ``h_ij``);
* formation pairs: a formation whose shortened steps would move its centroid toward another
  formation by more than half of their margin (tangent bound) takes the uniform step
  ``beta = min_i beta_i`` instead; a uniform step keeps its centroid (and the Kabsch fit) exactly
  where they were, and two halves add up to the margin (an earlier rule let each formation spend
  the whole margin against the other's unmoved centroid, so two together could break it).

`make_control_projection` is the physically realisable alternative: no state jump at all,
the Kabsch slots enter the proposed controls as a formation-keeping term, which the safety
filter then certifies.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from formctl.dynamics import OMEGA, THETA, V
from formctl.errors import ConfigError
from formctl.kabsch import KabschFit, centroids, kabsch_align, validate_alpha
from formctl.safety._block_kernels import safe_fraction_kernel, uniform_group_kernel
from formctl.safety.barriers import BarrierParams, group_barrier, obstacle_barrier, pair_barrier, workspace_barrier
from formctl.world import World

__all__ = ["SafeKabschProjection", "KabschControlTerm", "make_control_projection", "safe_step_fraction"]


def _limit(h: np.ndarray, slope: np.ndarray, share: float) -> np.ndarray:
    """Largest fraction ``t`` in [0, 1] with ``share * max(h, 0) + t * slope >= 0`` (slope: ``grad h . d``)."""
    room = share * np.maximum(h, 0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = np.where(slope < 0.0, room / -slope, np.inf)
    return np.clip(np.nan_to_num(t, nan=0.0, posinf=1.0), 0.0, 1.0)


def safe_step_fraction(poses: np.ndarray, step: np.ndarray, world: World, params: BarrierParams,
                       compiled: bool = True) -> np.ndarray:
    """Per-robot fraction ``beta (B, N)`` of the planar ``step (B, N, 2)`` (m) that keeps every
    robot, obstacle and workspace barrier of ``world`` (margins from ``params``) at
    ``poses (B, N, 3)`` non-negative, or not more negative than it was.

    ``compiled`` runs `formctl.safety._block_kernels.safe_fraction_kernel` (no ``(B, N, N)``
    temporaries; pairs farther than twice the step are skipped, their limit is 1); ``False``
    runs the numpy reference below (the same values)."""
    if compiled:
        beta = np.empty(poses.shape[:2])
        safe_fraction_kernel(
            np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]),
            np.ascontiguousarray(step[..., 0]), np.ascontiguousarray(step[..., 1]),
            np.ascontiguousarray(world.obstacles, dtype=float), np.ascontiguousarray(world.workspace, dtype=float),
            world.d_min + params.buffer, world.d_safe + params.buffer, float(world.robot_radius), params.workspace,
            beta,
        )
        return beta
    hp, gp = pair_barrier(poses, world.d_min + params.buffer)
    beta = _limit(hp, (gp * step[:, :, None, :]).sum(-1), 0.5).min(-1)
    if world.obstacles.shape[1]:
        ho, go = obstacle_barrier(poses, world.obstacles, world.d_safe + params.buffer)
        beta = np.minimum(beta, _limit(ho, (go * step[:, :, None, :]).sum(-1), 1.0).min(-1))
    if params.workspace:
        hw, gw = workspace_barrier(poses, world.workspace, world.robot_radius)
        beta = np.minimum(beta, _limit(hw, (gw * step[:, :, None, :]).sum(-1), 1.0).min(-1))
    return beta


@dataclass(frozen=True)
class SafeKabschProjection:
    """The Kabsch state projection, limited so that it cannot break a barrier (a `Projection`).

    Parameters
    ----------
    alpha : float
        Fraction of the way to the aligned slot, in [0, 1] (paper: 0.8).
    params : BarrierParams
        The same margins as the filter, so that a projected state keeps the filter feasible.
    """

    alpha: float = 0.8
    params: BarrierParams = field(default_factory=BarrierParams)
    name: str = "safe-state"

    def __post_init__(self) -> None:
        validate_alpha(self.alpha)

    def fractions(self, poses: np.ndarray, world: World, fit: KabschFit | None = None,
                  compiled: bool = True) -> np.ndarray:
        """The step fraction ``beta (B, N)`` each robot is allowed (``fit``: the Kabsch fit of ``poses``,
        when the caller has it; ``compiled=False`` runs the numpy reference of every part)."""
        fs = world.formations
        fit = kabsch_align(poses, fs) if fit is None else fit
        step = self.alpha * (fit.slots - poses[..., :2])
        beta = safe_step_fraction(poses, step, world, self.params, compiled=compiled)
        if fs.n_formations > 1 and compiled and fs.starts is not None:
            uniform_group_kernel(
                np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]),
                np.ascontiguousarray(step[..., 0]), np.ascontiguousarray(step[..., 1]), fs.starts.astype(np.int64),
                fs.counts.astype(np.int64), world.d_group + self.params.buffer, beta,
            )
        elif fs.n_formations > 1:
            d = world.d_group + self.params.buffer
            h0, grad = group_barrier(poses, fs, d)  # grad (B, M, M, 2): unit vectors from the others
            c0 = centroids(poses, fs)
            dc = centroids(poses[..., :2] + beta[..., None] * step, fs) - c0  # (B, M, 2)
            slope = (grad * dc[:, :, None, :]).sum(-1)  # (B, M, M)
            off = ~np.eye(fs.n_formations, dtype=bool)[None]
            worse = (off & (slope < -0.5 * np.maximum(h0, 0.0))).any(-1)  # (B, M): spends over half a margin
            member = fs.onehot.T[None] > 0  # (1, M, N)
            uniform = np.where(member, beta[:, None, :], np.inf).min(-1)  # (B, M)
            beta = np.where(worse[:, fs.group], uniform[:, fs.group], beta)
        return beta

    def project(self, poses: np.ndarray, world: World) -> np.ndarray:
        """Projected poses ``(B, N, 3)`` (headings unchanged)."""
        fit = kabsch_align(poses, world.formations)
        beta = self.fractions(poses, world, fit)
        out = poses.copy()
        out[..., :2] += (beta * self.alpha)[..., None] * (fit.slots - poses[..., :2])
        return out


@dataclass(frozen=True)
class KabschControlTerm:
    """Formation keeping as a control term (a `ControlTerm`): no state jump.

    With ``d = s_i - p_i`` the robot's offset from its Kabsch slot, split along its heading
    ``e`` and normal ``n``, the term steers the point ``lookahead`` ahead of the robot toward
    the slot at rate ``k = alpha / dt`` (so one step covers the fraction alpha of the offset,
    as the state projection would): ``v += k d.e`` and ``omega += k (d.n) / lookahead``, the
    inverse of the look-ahead point's input matrix ``[[e, lookahead n]]``. The heading-rate
    term changes sign when the robot reverses, so it always turns toward the slot in the
    direction of travel (without that, reversing robots turned away; measured in docs/safety.md).

    Parameters
    ----------
    alpha : float
        In [0, 1] (paper: 0.8).
    lookahead : float
        Distance of the steered point ahead of the robot, metres (> 0).
    """

    alpha: float = 0.8
    lookahead: float = 0.25
    name: str = "control"

    def __post_init__(self) -> None:
        validate_alpha(self.alpha)
        if not (np.isfinite(self.lookahead) and self.lookahead > 0.0):
            raise ConfigError(f"lookahead: must be a finite number > 0 (metres), got {self.lookahead}")

    def apply(self, poses: np.ndarray, controls: np.ndarray, world: World) -> np.ndarray:
        """Controls ``(B, N, 2)`` with the formation-keeping term added (not yet clipped)."""
        fit = kabsch_align(poses, world.formations)
        d = fit.slots - poses[..., :2]
        th = poses[..., THETA]
        c, s = np.cos(th), np.sin(th)
        along = d[..., 0] * c + d[..., 1] * s
        cross = -d[..., 0] * s + d[..., 1] * c
        k = self.alpha / world.dt
        out = np.array(controls, dtype=float, copy=True)
        out[..., V] += k * along
        out[..., OMEGA] += k * cross / self.lookahead * np.where(out[..., V] < 0.0, -1.0, 1.0)
        return out


def make_control_projection(alpha: float = 0.8, lookahead: float = 0.25) -> KabschControlTerm:
    """The ``control`` projection mode: Kabsch slots as a formation-keeping control term.

    Parameters
    ----------
    alpha : float
        In [0, 1].
    lookahead : float
        Metres ahead of the robot of the point steered to the slot.
    """
    return KabschControlTerm(alpha=alpha, lookahead=lookahead)
