"""The CBF-QP safety filter, centralised and decentralised.

Each control step, for every environment, the filter solves

    min_v  1/2 ||v - v_prop||^2   s.t.   A v >= b  (barrier rows, `formctl.safety.barriers`),
                                         -v_max <= v <= v_max

and returns ``(v, clip(omega_prop))``. The rows are exact discrete-time CBF conditions for the
Euler unicycle and involve only the forward speeds, so the 2N-variable problem over
``(v, omega)`` separates exactly: ``omega`` is only clipped, and the QP has N variables.

Order of attempts, per environment (never the unfiltered proposal):

1. *pass-through*: the clipped proposal already meets every row, so it is the optimum;
2. *hard QP* through the chosen qpsolvers backend (rows that hold for every ``v`` in the
   box are dropped first: exactly redundant), warm-started from the last step where the
   backend uses it, and re-checked here to 1e-6 independently of the backend;
3. *slack-relaxed QP*: rows that hold at the current state stay hard, rows already violated
   (after a disturbance) get one shared slack with penalty ``slack_penalty``; ``v = 0``
   is feasible for it, so it always has a solution; accepted if, re-checked, its worst
   violation is no larger than braking's;
4. *braking*: ``v = 0`` (heading rate kept), which leaves every position, hence every
   barrier, unchanged in the nominal plant.

The decentralised filter gives every robot its own one-variable problem over the rows it
senses (`formctl.safety.barriers.decentral_rows`); a one-dimensional QP is a projection on an
interval, solved exactly and vectorised over all robots and environments (``solver="exact"``,
the default), or through a qpsolvers backend as one separable QP per environment.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from formctl.dynamics import OMEGA, V, check_finite
from formctl.errors import ConfigError, StateError
from formctl.pipeline import FilterResult
from formctl.safety._kernels import central_rows_kernel, decentral_interval_kernel, steer_kernel
from formctl.safety.barriers import (
    BarrierParams,
    central_pattern,
    decentral_rows,
)
from formctl.safety.solvers import PERSISTENT, PersistentOsqp, check_solver, solve_qp
from formctl.world import World

__all__ = [
    "CentralCbfFilter",
    "DecentralCbfFilter",
    "make_central_filter",
    "make_decentral_filter",
    "row_violation",
    "steer_blocked",
]

#: Row check tolerance, metres (rows are in metres of next-step barrier).
TOL = 1e-6


def row_violation(A: np.ndarray, b: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortfall ``max(0, b - A v)`` of every row, metres.

    ``A (..., R, N)``, ``b (..., R)``, ``v (..., N)``; masked rows (``b = -inf``) give 0.
    """
    return np.maximum(b - np.einsum("...rn,...n->...r", A, v), 0.0)


def _check_inputs(poses: np.ndarray, controls: np.ndarray, world: World) -> None:
    n = world.n_robots
    if poses.ndim != 3 or poses.shape[1:] != (n, 3):
        raise StateError(f"filter: poses must have shape (B, {n}, 3), got {poses.shape}")
    if controls.shape != poses.shape[:2] + (2,):
        raise StateError(f"filter: controls must have shape {poses.shape[:2] + (2,)}, got {controls.shape}")
    if poses.shape[0] != world.batch:
        raise StateError(f"filter: {poses.shape[0]} environments in poses, world has {world.batch}")
    check_finite(poses, "filter: pose")
    check_finite(controls, "filter: proposed control")


def _box_needed(A: np.ndarray, b: np.ndarray, v_max: float) -> np.ndarray:
    """Rows not implied by the box ``|v| <= v_max`` (``min_box A v = -v_max sum |A| < b``)."""
    return -v_max * np.abs(A).sum(-1) < b


def _box(n: int, vmax: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Identity cost and speed bounds of an n-robot QP (fresh arrays: some backends need writable ones)."""
    return np.eye(n), np.full(n, -vmax), np.full(n, vmax)


def _kernel_constants(world: World, params: BarrierParams) -> tuple:
    fs = world.formations
    return (
        np.ascontiguousarray(world.obstacles, dtype=float),
        np.ascontiguousarray(fs.group, dtype=np.int64),
        np.ascontiguousarray(fs.counts, dtype=float),
        np.ascontiguousarray(world.workspace, dtype=float),
    )


def _central_kernel_rows(
    poses: np.ndarray, v: np.ndarray, world: World, params: BarrierParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`central_rows` compiled: ``A (B, R, N)``, ``h (B, R)``, ``needed (B, R)``, ``A v - b (B, R)``."""
    bsz, n = v.shape
    m = world.formations.n_formations
    r = n * (n - 1) // 2 + n * world.obstacles.shape[1] + m * (m - 1) // 2 + (4 * n if params.workspace else 0)
    A = np.zeros((bsz, r, n))
    h = np.empty((bsz, r))
    needed = np.empty((bsz, r), dtype=np.bool_)
    margin = np.empty((bsz, r))
    obs, group, counts, ws = _kernel_constants(world, params)
    central_rows_kernel(
        np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]), np.ascontiguousarray(poses[..., 2]),
        np.ascontiguousarray(v), obs, group, counts, ws, float(world.dt), params.gamma,
        world.d_min + params.buffer, world.d_safe + params.buffer, world.d_group + params.buffer,
        float(world.robot_radius), params.workspace, float(world.v_max), A, h, needed, margin,
    )
    return A, h, needed, margin


def _violated(rows_h: np.ndarray) -> np.ndarray:
    """Rows already violated at the current state (they may take slack)."""
    return rows_h < 0.0



def _certified_controls(
    poses: np.ndarray, controls: np.ndarray, v_prop: np.ndarray, v_safe: np.ndarray, world: World,
    params: BarrierParams, steer: bool,
) -> np.ndarray:
    """Controls ``(B, N, 2)`` from certified speeds ``v_safe``; omega is only clipped (the rows do
    not involve it), then turned along blocking barriers when ``steer``."""
    u = np.empty(controls.shape)
    u[..., V] = v_safe
    u[..., OMEGA] = np.clip(controls[..., OMEGA], -world.omega_max, world.omega_max)
    if steer:
        u[..., OMEGA] = steer_blocked(poses, v_prop, v_safe, u[..., OMEGA], world, params)
    return u

@dataclass
class CentralCbfFilter:
    """One QP over all robots of an environment (a `SafetyFilter`).

    Parameters
    ----------
    solver : str
        Installed qpsolvers backend, or ``osqp-persistent`` (OSQP set up once per environment,
        then updated and warm-started; `formctl.safety.solvers.PersistentOsqp`).
    params : BarrierParams
    slack_penalty : float
        Weight of the squared slack in the relaxed problem (dimensionless per m^2).
        (``qp_seconds`` accumulates the wall time spent inside the backend, for benchmarks.)
    steer : bool
        Turn robots the filter has slowed along the blocking barrier (`steer_blocked`);
        ``False`` gives the plain minimally invasive filter (heading rate only clipped).
    """

    solver: str
    params: BarrierParams = field(default_factory=BarrierParams)
    slack_penalty: float = 1e6
    steer: bool = True
    name: str = "central"
    qp_seconds: float = field(default=0.0, init=False, repr=False)
    _warm: np.ndarray | None = field(default=None, init=False, repr=False)
    _persistent: PersistentOsqp | None = field(default=None, init=False, repr=False)

    def filter(self, poses: np.ndarray, controls: np.ndarray, world: World) -> FilterResult:
        """Certify ``controls (B, N, 2)`` at ``poses (B, N, 3)``; see the module docstring."""
        t0 = time.perf_counter()
        _check_inputs(poses, controls, world)
        bsz, n = controls.shape[:2]
        vmax = world.v_max
        v = np.clip(controls[..., V], -vmax, vmax)
        A, h, needed, margin = _central_kernel_rows(poses, v, world, self.params)
        b = -self.params.gamma * h
        out = v.copy()
        solved = margin.min(-1, initial=0.0) >= 0.0
        if self._warm is None or self._warm.shape != v.shape:
            self._warm = np.zeros_like(v)
        eye, lb, ub = _box(n, vmax)
        touched = np.flatnonzero(~solved)
        slack = np.zeros(bsz)
        for e in touched:
            Ae, be = A[e], b[e]
            keep = needed[e]
            if self.solver in PERSISTENT:
                res = self._persistent_for(world, A.shape[1:]).solve(int(e), Ae, be, keep, v[e])
            else:
                res = solve_qp(self.solver, eye, -v[e], -Ae[keep], -be[keep], lb, ub, initvals=self._warm[e])
            self.qp_seconds += res.seconds
            if res.found:
                x = np.clip(res.x, -vmax, vmax)
                m_e = Ae @ x - be  # re-check here, independently of the backend
                if m_e.min() >= -TOL:
                    out[e], solved[e], margin[e] = x, True, m_e
                    continue
            out[e] = self._relaxed(Ae, be, h[e], v[e], vmax)
            margin[e] = Ae @ out[e] - be
            slack[e] = np.maximum(-margin[e], 0.0).sum()
        self._warm = out  # a fresh array every call
        active = ((np.abs(margin) <= TOL) & needed).sum(-1)
        u = _certified_controls(poses, controls, v, out, world, self.params, self.steer)
        return FilterResult(
            controls=u,
            solved=solved,
            fallback=~solved,
            slack=slack,
            active=active,
            solve_time=time.perf_counter() - t0,
        )

    def _persistent_for(self, world: World, shape: tuple[int, int]) -> PersistentOsqp:
        """The set-up-once OSQP workspaces, rebuilt only when the row structure changes."""
        if self._persistent is None or self._persistent.shape != shape:
            self._persistent = PersistentOsqp(central_pattern(world, self.params), world.v_max)
        return self._persistent

    def _relaxed(self, A: np.ndarray, b: np.ndarray, h: np.ndarray, v: np.ndarray, vmax: float) -> np.ndarray:
        """Slack-relaxed solve for one environment, else braking; returns ``v (N,)``."""
        n = len(v)
        soft = _violated(h)
        hard = ~soft & _box_needed(A, b, vmax)
        brake = np.zeros(n)
        worst_brake = row_violation(A, b, brake).max(initial=0.0)
        if soft.any():
            k = int(soft.sum())
            G = np.vstack([np.hstack([-A[hard], np.zeros((int(hard.sum()), 1))]),
                           np.hstack([-A[soft], -np.ones((k, 1))])])
            hv = np.concatenate([-b[hard], -b[soft]])
            P = np.diag(np.r_[np.ones(n), self.slack_penalty])
            q = np.r_[-v, 0.0]
            smax = max(float(b[soft].max()), 0.0) + 1.0
            backend = "osqp" if self.solver in PERSISTENT else self.solver
            res = solve_qp(backend, P, q, G, hv, np.r_[np.full(n, -vmax), 0.0], np.r_[np.full(n, vmax), smax])
            if res.found:
                x = np.clip(res.x[:n], -vmax, vmax)
                viol = row_violation(A, b, x)
                if (viol[hard] <= TOL).all() and viol.max(initial=0.0) <= worst_brake + TOL:
                    return x
        return brake


@dataclass
class DecentralCbfFilter:
    """Every robot filters its own speed from what it senses (a `SafetyFilter`).

    Parameters
    ----------
    solver : str
        ``"exact"`` (closed-form interval projection, vectorised) or an installed qpsolvers
        backend (one separable QP per environment, for comparison).
    params : BarrierParams
    sensing_radius : float
        Robots and obstacle surfaces within this distance are sensed, metres. It must exceed
        ``d_min + buffer + 2 dt v_max / gamma`` (and ``d_safe + buffer + dt v_max / gamma``) for
        the joint guarantee: rows beyond it can never bind (checked per call).
    steer : bool
        As for `CentralCbfFilter`.
    """

    solver: str = "exact"
    params: BarrierParams = field(default_factory=BarrierParams)
    sensing_radius: float = 2.0
    steer: bool = True
    name: str = "decentral"
    qp_seconds: float = field(default=0.0, init=False, repr=False)

    def reach(self, world: World) -> float:
        """Smallest sensing radius that keeps the guarantee in ``world``, metres."""
        move = world.dt * world.v_max / self.params.gamma
        return max(world.d_min + self.params.buffer + 2.0 * move, world.d_safe + self.params.buffer + move)

    def filter(self, poses: np.ndarray, controls: np.ndarray, world: World) -> FilterResult:
        """Certify ``controls (B, N, 2)`` at ``poses (B, N, 3)`` robot by robot."""
        t0 = time.perf_counter()
        _check_inputs(poses, controls, world)
        if self.sensing_radius < self.reach(world):
            raise ConfigError(
                f"sensing_radius: {self.sensing_radius} m is below {self.reach(world):.3f} m, the distance within "
                f"which a neighbour can violate a barrier in one step; the decentral guarantee would not hold"
            )
        vmax = world.v_max
        v = np.clip(controls[..., V], -vmax, vmax)
        if self.solver == "exact":
            out, feasible, active, short = self._kernel(poses, v, world)
            bad = ~feasible | (short > TOL)
            rows = None
        else:
            rows = decentral_rows(poses, world, self.params, self.sensing_radius)
            A, b = rows.A, rows.b  # (B, N, R)
            lo, hi, zero_bad = _interval(A, b, vmax)
            feasible = (lo <= hi + TOL) & ~zero_bad
            out, failed = self._qp(A, b, v, feasible, np.clip(v, lo, np.maximum(lo, hi)), vmax)
            bad = ~feasible | failed | ((b - A * out[..., None]) > TOL).any(-1)
        if bad.any():
            rows = decentral_rows(poses, world, self.params, self.sensing_radius) if rows is None else rows
            A, b = rows.A, rows.b
            out[bad] = _relaxed_1d(A[bad], b[bad], rows.h[bad], v[bad], vmax)
        if rows is not None:
            short = (b - A * out[..., None]).clip(min=0.0).sum(-1)
            active = ((np.abs(A * out[..., None] - b) <= TOL) & (A != 0)).sum(-1)
        solved = ~bad.any(-1)
        u = _certified_controls(poses, controls, v, out, world, self.params, self.steer)
        return FilterResult(
            controls=u,
            solved=solved,
            fallback=~solved,
            slack=np.where(solved, 0.0, short.sum(-1)),
            active=active.sum(-1),
            solve_time=time.perf_counter() - t0,
        )

    def _kernel(self, poses: np.ndarray, v: np.ndarray, world: World) -> tuple[np.ndarray, ...]:
        """Closed-form interval projection of every robot (compiled): speeds, feasible, active rows, shortfall."""
        shape = v.shape
        out, short = np.empty(shape), np.empty(shape)
        feasible = np.empty(shape, dtype=np.bool_)
        active = np.empty(shape, dtype=np.int64)
        obs, group, counts, ws = _kernel_constants(world, self.params)
        p = self.params
        decentral_interval_kernel(
            np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]),
            np.ascontiguousarray(poses[..., 2]), np.ascontiguousarray(v), obs, group, counts, ws, float(world.dt),
            p.gamma, world.d_min + p.buffer, world.d_safe + p.buffer, world.d_group + p.buffer,
            float(world.robot_radius), p.workspace, float(world.v_max), float(self.sensing_radius), TOL,
            out, feasible, active, short,
        )
        return out, feasible, active, short

    def _qp(self, A: np.ndarray, b: np.ndarray, v: np.ndarray, feasible: np.ndarray, out: np.ndarray,
            vmax: float) -> tuple[np.ndarray, np.ndarray]:
        """The same per-robot problems as one separable QP per environment through ``self.solver``.

        Returns the speeds ``(B, N)`` and where the backend failed ``(B, N)`` (those robots fall back).
        """
        n = A.shape[1]
        out, failed = out.copy(), np.zeros(out.shape, dtype=bool)
        lb, ub = np.full(n, -vmax), np.full(n, vmax)
        eye = np.eye(n)
        passes = ((b - A * v[..., None]) <= 0.0).all((-1, -2))
        for e in np.flatnonzero(feasible.all(-1) & ~passes):
            i, k = np.nonzero(np.isfinite(b[e]) & (A[e] != 0))
            G = np.zeros((len(i), n))
            G[np.arange(len(i)), i] = -A[e, i, k]
            res = solve_qp("osqp" if self.solver in PERSISTENT else self.solver, eye, -v[e], G, -b[e, i, k], lb, ub)
            self.qp_seconds += res.seconds
            if res.found:
                out[e] = np.clip(res.x, -vmax, vmax)
            else:
                failed[e] = True
        out[passes] = v[passes]
        return out, failed


def steer_blocked(
    poses: np.ndarray, v_prop: np.ndarray, v_out: np.ndarray, omega: np.ndarray, world: World, params: BarrierParams
) -> np.ndarray:
    """Heading rates ``(B, N)`` that turn robots the filter has slowed along the blocking barrier.

    The rows bound only the speeds, so any heading rate keeps the step certified; a robot whose
    speed the filter cut by more than 5 % of ``v_max`` is turned, within ``omega_max``, to the
    tangent of the barrier with the smallest value among those opposing its motion (the tangent
    closer to its motion, preferring its right-hand side in a tie, so that two robots or
    formations meeting head-on pass each other instead of waiting forever). Other robots keep
    ``omega (B, N)``.

    Parameters
    ----------
    poses : ndarray, shape (B, N, 3)
    v_prop, v_out : ndarray, shape (B, N)
        Proposed (clipped) and filtered speeds, m/s.
    omega : ndarray, shape (B, N)
        Heading rates to start from, rad/s.
    world : World
    params : BarrierParams

    Returns
    -------
    ndarray, shape (B, N)
        Heading rates, rad/s, within ``omega_max``.
    """
    blocked = np.abs(v_out) < np.abs(v_prop) - 0.05 * world.v_max
    if not blocked.any():
        return omega
    sign = np.where(v_prop < 0.0, -1.0, 1.0)
    out = np.array(omega, dtype=float, copy=True)
    obs, group, counts, ws = _kernel_constants(world, params)
    steer_kernel(
        np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]), np.ascontiguousarray(poses[..., 2]),
        sign, obs, group, counts, ws, world.d_min + params.buffer, world.d_safe + params.buffer,
        world.d_group + params.buffer, float(world.robot_radius), params.workspace, blocked, float(world.dt),
        float(world.omega_max), out,
    )
    return out


def _interval(A: np.ndarray, b: np.ndarray, vmax: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feasible interval ``[lo, hi]`` of ``a_k v >= b_k`` within ``|v| <= vmax`` per robot.

    Also returns whether a row with ``a_k = 0`` and ``b_k > 0`` makes the robot infeasible.
    ``A, b`` are ``(..., R)``; outputs are ``(...)``.
    """
    pos, neg = A > 0.0, A < 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = b / A
    lo = np.maximum(np.where(pos, ratio, -np.inf).max(-1), -vmax)
    hi = np.minimum(np.where(neg, ratio, np.inf).min(-1), vmax)
    zero_bad = (~pos & ~neg & (b > TOL)).any(-1)
    return lo, hi, zero_bad


def _relaxed_1d(A: np.ndarray, b: np.ndarray, h: np.ndarray, v: np.ndarray, vmax: float) -> np.ndarray:
    """Exact slack-relaxed solution for single robots ``(K, R)``: rows satisfied now stay hard, the
    worst shortfall of the violated rows is minimised (the limit of an infinite slack penalty),
    ties broken toward the proposal ``v (K,)``. Braking (0) is a candidate, so the answer is never
    worse than braking."""
    soft = (h < 0.0) & np.isfinite(b)
    lo, hi, _ = _interval(np.where(soft, 0.0, A), np.where(soft, -np.inf, b), vmax)
    # candidates: interval ends, 0, each violated row's zero crossing, each pair's crossing
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = np.where(soft & (A != 0), b / A, 0.0)
        da = A[:, :, None] - A[:, None, :]
        pair = np.where(soft[:, :, None] & soft[:, None, :] & (da != 0), (b[:, :, None] - b[:, None, :]) / da, 0.0)
    cand = np.concatenate([lo[:, None], hi[:, None], np.zeros((len(v), 1)), v[:, None], cross,
                           pair.reshape(len(v), -1)], axis=1)
    cand = np.clip(cand, lo[:, None], hi[:, None])
    short = np.where(soft[:, None, :], b[:, None, :] - A[:, None, :] * cand[:, :, None], 0.0).max(-1).clip(min=0.0)
    score = short + 1e-9 * np.abs(cand - v[:, None])
    return cand[np.arange(len(v)), score.argmin(-1)]


_PARAM_KEYS = {f.name for f in fields(BarrierParams)}


def _split_options(options: dict[str, Any], own: set[str], factory: str) -> tuple[BarrierParams, dict[str, Any]]:
    unknown = set(options) - _PARAM_KEYS - own
    if unknown:
        raise ConfigError(
            f"{factory}: unknown option(s) {', '.join(sorted(unknown))}; "
            f"known: {', '.join(sorted(_PARAM_KEYS | own))}"
        )
    params = BarrierParams(**{k: v for k, v in options.items() if k in _PARAM_KEYS})
    return params, {k: v for k, v in options.items() if k in own}


def make_central_filter(solver: str | None = None, **options: Any) -> CentralCbfFilter:
    """The centralised CBF-QP filter (registry name ``central``).

    Parameters
    ----------
    solver : str, optional
        qpsolvers backend (default `formctl.safety.solvers.DEFAULT_SOLVER`).
    **options
        ``gamma``, ``buffer``, ``workspace`` (`BarrierParams`), ``slack_penalty`` and ``steer``.

    Raises
    ------
    SolverNotFoundError
        If the backend is unknown or not installed.
    ConfigError
        For an unknown option or an invalid value.
    """
    params, own = _split_options(options, {"slack_penalty", "steer"}, "central filter")
    return CentralCbfFilter(solver=check_solver(solver), params=params, **own)


def make_decentral_filter(solver: str | None = None, **options: Any) -> DecentralCbfFilter:
    """The decentralised CBF filter (registry name ``decentral``).

    Parameters
    ----------
    solver : str, optional
        ``"exact"`` (default: closed form) or a qpsolvers backend.
    **options
        ``gamma``, ``buffer``, ``workspace`` (`BarrierParams`), ``sensing_radius`` (m) and ``steer``.

    Raises
    ------
    SolverNotFoundError
        If a named backend is unknown or not installed.
    ConfigError
        For an unknown option or an invalid value.
    """
    params, own = _split_options(options, {"sensing_radius", "steer"}, "decentral filter")
    name = "exact" if solver is None or str(solver).lower() == "exact" else check_solver(solver)
    return DecentralCbfFilter(solver=name, params=params, **own)
