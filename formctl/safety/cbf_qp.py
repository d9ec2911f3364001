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
3. *relaxed QP, by priority* (`formctl.safety.fallback.relaxed_speeds`): hard rows are the CBF rows of the barriers that hold
   now and, for every barrier already violated, ``A v >= 0`` (its tangent bound: it ends no lower
   than braking would leave it); together they imply "no new physical contact" (robot pairs
   ``>= d_min``, bodies outside obstacles, inside the workspace), see `_contact_rows`. Only the
   violated CBF rows are relaxed, one shared slack per priority class (`PRIORITY`: obstacle and
   workspace margins, then robot pairs, then formation pairs), class by class, each slack fixed
   at its minimum before the next; ``v = 0`` is feasible for every stage. Every answer is
   re-checked here; the speeds are then scaled toward 0 (a blend with braking, exact because the
   rows are linear) until every contact row holds without tolerance;
4. *braking*: ``v = 0`` (heading rate kept), which leaves every position, hence every
   barrier, unchanged in the nominal plant.

The heading rate never enters a row: the Euler step moves the position by ``dt v e(theta_k)``
with the *current* heading, so the omega that `steer_blocked` chooses after the speeds are
certified changes only the next heading, and the statements above hold for the returned controls.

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
from formctl.safety._qp_kernels import central_qp_kernel
from formctl.safety.barriers import (
    BarrierParams,
    central_pattern,
    decentral_rows,
)
from formctl.safety.blocks import solve_blocks
from formctl.safety.fallback import (
    TOL,
    _box,
    _contact_blend,
    _contact_rows,
    _interval,
    _relaxed_1d,
    central_kinds,
    relaxed_speeds,
    row_violation,
)
from formctl.safety.solvers import BATCHED, PERSISTENT, PersistentOsqp, check_solver, solve_qp
from formctl.world import World

__all__ = [
    "CentralCbfFilter",
    "DecentralCbfFilter",
    "make_central_filter",
    "make_decentral_filter",
    "row_violation",
    "steer_blocked",
]

def _as_real(array: Any, name: str) -> np.ndarray:
    if type(array) is np.ndarray and array.dtype == np.float64:  # the common case, checked cheaply
        return array
    arr = np.asarray(array)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
                                   or arr.dtype == np.bool_):
        raise StateError(f"filter: {name} must be an array of real numbers, got dtype {arr.dtype}")
    return np.asarray(arr, dtype=float)


def _check_inputs(poses: Any, controls: Any, world: World) -> tuple[np.ndarray, np.ndarray]:
    """``poses (B, N, 3)`` and ``controls (B, N, 2)`` as float arrays, or `StateError` naming the argument."""
    n, bsz = world.n_robots, world.batch
    poses, controls = _as_real(poses, "poses"), _as_real(controls, "controls")
    for name, arr, k in (("poses", poses, 3), ("controls", controls, 2)):
        if arr.shape == (n, k):
            raise StateError(f"filter: {name} must be batched, shape ({bsz}, {n}, {k}); got one environment's "
                             f"{arr.shape}: pass {name}[None]")
        if arr.ndim != 3 or arr.shape != (bsz, n, k):
            raise StateError(f"filter: {name} must have shape ({bsz}, {n}, {k}) (environments, robots, "
                             f"{'x y theta' if k == 3 else 'v omega'}), got {arr.shape}")
    check_finite(poses, "filter: poses")
    check_finite(controls, "filter: controls")
    return poses, controls


def _kernel_constants(world: World, params: BarrierParams) -> tuple:
    fs = world.formations
    return (
        np.ascontiguousarray(world.obstacles, dtype=float),
        np.ascontiguousarray(fs.group, dtype=np.int64),
        np.ascontiguousarray(fs.counts, dtype=float),
        np.ascontiguousarray(world.workspace, dtype=float),
    )


def _row_count(world: World, params: BarrierParams) -> int:
    """Rows of `central_rows` per environment."""
    n, m = world.n_robots, world.formations.n_formations
    return n * (n - 1) // 2 + n * world.obstacles.shape[1] + m * (m - 1) // 2 + (4 * n if params.workspace else 0)


def _central_kernel_rows(
    poses: np.ndarray, v: np.ndarray, world: World, params: BarrierParams, envs: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`central_rows` compiled: ``A (B, R, N)``, ``h (B, R)``, ``needed (B, R)``, ``A v - b (B, R)``
    (of the environments ``envs`` of ``world`` only, when given: ``poses`` and ``v`` are theirs)."""
    bsz, n = v.shape
    r = _row_count(world, params)
    A = np.zeros((bsz, r, n))
    h = np.empty((bsz, r))
    needed = np.empty((bsz, r), dtype=np.bool_)
    margin = np.empty((bsz, r))
    obs, group, counts, ws = _kernel_constants(world, params)
    if envs is not None:
        obs = np.ascontiguousarray(obs[envs])
    central_rows_kernel(
        np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]), np.ascontiguousarray(poses[..., 2]),
        np.ascontiguousarray(v), obs, group, counts, ws, float(world.dt), params.gamma,
        world.d_min + params.buffer, world.d_safe + params.buffer, world.d_group + params.buffer,
        float(world.robot_radius), params.workspace, float(world.v_max), A, h, needed, margin,
    )
    return A, h, needed, margin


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
    block_above : int
        Worlds with at least this many robots are solved block by block (`formctl.safety.blocks`:
        rows only for pairs within reach, one small QP per interacting crowd, linear cost); smaller
        ones keep the single QP per environment, which is already fast there and reproduces the
        recorded rollouts bit for bit. ``0`` always splits.

    State between calls: the last certified speeds (``_warm``, the warm start of the backends
    that use one; rebuilt when the batch shape changes) and, for ``osqp-persistent``, one OSQP
    workspace per environment. They change how fast a backend converges (and its answer within
    its tolerance), never what is certified; call `reset` before reusing one filter object for an unrelated run (a new
    episode, another world) to start cold and reproducibly.
    """

    solver: str
    params: BarrierParams = field(default_factory=BarrierParams)
    slack_penalty: float = 1e6
    steer: bool = True
    block_above: int = 32
    name: str = "central"
    qp_seconds: float = field(default=0.0, init=False, repr=False)
    _warm: np.ndarray | None = field(default=None, init=False, repr=False)
    _persistent: PersistentOsqp | None = field(default=None, init=False, repr=False)

    def filter(self, poses: np.ndarray, controls: np.ndarray, world: World) -> FilterResult:
        """Certify ``controls (B, N, 2)`` at ``poses (B, N, 3)``; see the module docstring."""
        t0 = time.perf_counter()
        poses, controls = _check_inputs(poses, controls, world)
        bsz, n = controls.shape[:2]
        vmax = world.v_max
        v = np.clip(controls[..., V], -vmax, vmax)
        if self._warm is None or self._warm.shape != v.shape:
            self._warm = np.zeros_like(v)
        if n >= self.block_above:
            ans = solve_blocks(poses, v, world, self.params, self.solver, self.slack_penalty, self._warm)
            self.qp_seconds += ans.seconds
            self._warm = ans.out
            return FilterResult(
                controls=_certified_controls(poses, controls, v, ans.out, world, self.params, self.steer),
                solved=ans.solved, fallback=~ans.solved, slack=ans.slack, active=ans.active,
                solve_time=time.perf_counter() - t0,
            )
        if self.solver == BATCHED:
            return self._filter_batched(poses, controls, v, world, t0)
        A, h, needed, margin = _central_kernel_rows(poses, v, world, self.params)
        b = -self.params.gamma * h
        out = v.copy()
        solved = margin.min(-1, initial=0.0) >= 0.0
        touched = np.flatnonzero(~solved)
        if touched.size:
            eye, lb, ub = _box(n, vmax)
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
            out[e], sec = relaxed_speeds(Ae, be, h[e], v[e], central_kinds(world, self.params), world, self.params,
                                         self.solver, self.slack_penalty)
            self.qp_seconds += sec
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

    def _filter_batched(self, poses: np.ndarray, controls: np.ndarray, v: np.ndarray, world: World,
                        t0: float) -> FilterResult:
        """``solver="batched"``: rows, pass-through test, QP and re-check of every environment in one
        compiled pass (`formctl.safety._qp_kernels.central_qp_kernel`); the environments it could not
        certify take the fallback chain here, exactly as after a failed backend QP."""
        bsz, n = v.shape
        p = self.params
        out, status, active = np.empty((bsz, n)), np.empty(bsz, dtype=np.int64), np.empty(bsz, dtype=np.int64)
        obs, group, counts, ws = _kernel_constants(world, p)
        t = time.perf_counter()
        central_qp_kernel(
            np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]),
            np.ascontiguousarray(poses[..., 2]), v, obs, group, counts, ws, float(world.dt), p.gamma,
            world.d_min + p.buffer, world.d_safe + p.buffer, world.d_group + p.buffer, float(world.robot_radius),
            p.workspace, float(world.v_max), TOL, _row_count(world, p), out, status, active,
        )
        self.qp_seconds += time.perf_counter() - t
        slack = np.zeros(bsz)
        failed = np.flatnonzero(status == 2)
        if failed.size:
            A, h, needed, _ = _central_kernel_rows(poses[failed], v[failed], world, p, envs=failed)
            kinds = central_kinds(world, p)
            vmax = float(world.v_max)
            for j, e in enumerate(failed):
                be = -p.gamma * h[j]
                # The projection method gave up (it can, on degenerate row sets): DAQP on the same
                # QP first, then the relaxation, as after a failed backend QP.
                rows = needed[j]
                res = solve_qp("daqp", np.eye(n), -v[e], -A[j][rows], -be[rows], np.full(n, -vmax), np.full(n, vmax))
                self.qp_seconds += res.seconds
                if res.found:
                    x = np.clip(res.x, -vmax, vmax)
                    m_e = A[j] @ x - be
                    if m_e.min(initial=0.0) >= -TOL:
                        out[e], status[e] = x, 1
                        active[e] = ((np.abs(m_e) <= TOL) & needed[j]).sum()
                        continue
                out[e], sec = relaxed_speeds(A[j], be, h[j], v[e], kinds, world, p, self.solver, self.slack_penalty)
                self.qp_seconds += sec
                m_e = A[j] @ out[e] - be
                slack[e] = np.maximum(-m_e, 0.0).sum()
                active[e] = ((np.abs(m_e) <= TOL) & needed[j]).sum()
        self._warm = out
        solved = status < 2
        return FilterResult(
            controls=_certified_controls(poses, controls, v, out, world, p, self.steer), solved=solved,
            fallback=~solved, slack=slack, active=active, solve_time=time.perf_counter() - t0,
        )

    def _persistent_for(self, world: World, shape: tuple[int, int]) -> PersistentOsqp:
        """The set-up-once OSQP workspaces, rebuilt only when the row structure changes."""
        if self._persistent is None or self._persistent.shape != shape:
            self._persistent = PersistentOsqp(central_pattern(world, self.params), world.v_max)
        return self._persistent

    def reset(self) -> None:
        """Forget the warm start and the persistent OSQP workspaces (start of a new run)."""
        self._warm = None
        self._persistent = None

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

    It keeps no state between calls; `reset` exists for symmetry and does nothing.
    """

    solver: str = "exact"
    params: BarrierParams = field(default_factory=BarrierParams)
    sensing_radius: float = 2.0
    steer: bool = True
    name: str = "decentral"
    qp_seconds: float = field(default=0.0, init=False, repr=False)

    def reset(self) -> None:
        """Nothing to forget: the decentral filter keeps no state between calls (for symmetry with
        `CentralCbfFilter.reset`)."""

    def reach(self, world: World) -> float:
        """Smallest sensing radius that keeps the guarantee in ``world``, metres."""
        move = world.dt * world.v_max / self.params.gamma
        return max(world.d_min + self.params.buffer + 2.0 * move, world.d_safe + self.params.buffer + move)

    def filter(self, poses: np.ndarray, controls: np.ndarray, world: World) -> FilterResult:
        """Certify ``controls (B, N, 2)`` at ``poses (B, N, 3)`` robot by robot."""
        t0 = time.perf_counter()
        poses, controls = _check_inputs(poses, controls, world)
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
            out[bad] = _relaxed_1d(A[bad], b[bad], rows.h[bad], rows.kind, v[bad], vmax)
            share = np.where(rows.kind == 0, 0.5, 1.0)  # a pair's contact row is shared half and half
            bc = _contact_rows(rows.h[bad], rows.kind, world, self.params, share)
            out[bad] *= _contact_blend(A[bad] * out[bad][:, None], bc)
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
    out = np.array(omega, dtype=float, copy=True)
    obs, group, counts, ws = _kernel_constants(world, params)
    turned = steer_kernel(
        np.asarray(poses, dtype=float), np.ascontiguousarray(v_prop, dtype=float),
        np.ascontiguousarray(v_out, dtype=float), 0.05 * world.v_max, obs, group, counts, ws,
        world.d_min + params.buffer, world.d_safe + params.buffer, world.d_group + params.buffer,
        float(world.robot_radius), params.workspace, float(world.dt), float(world.omega_max), out,
    )
    return out if turned else omega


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
        ``gamma``, ``buffer``, ``workspace`` (`BarrierParams`), ``slack_penalty``, ``steer`` and
        ``block_above`` (robots from which the QP is split into interaction blocks).

    Raises
    ------
    SolverNotFoundError
        If the backend is unknown or not installed.
    ConfigError
        For an unknown option or an invalid value.
    """
    params, own = _split_options(options, {"slack_penalty", "steer", "block_above"}, "central filter")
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
