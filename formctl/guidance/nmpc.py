"""NMPC formation guidance with casadi: sequential multiple-shooting MPC, one body per formation.

Each formation's rigid body is its centroid ``p`` driven by a velocity ``v`` (the template has
no nonholonomic constraint; its robots, the unicycles, track their slots with the LQR-designed
look-ahead law of `formctl.guidance.virtual_structure`). Every step, for every environment and
formation ``m`` (in priority order), the problem

    min  sum_k q_k |p_{k+1} - ref_k|^2 + r_v |v_k|^2 + r_d |v_k - v_{k-1}|^2 + penalties(s)
    s.t. x_{k+1} = [p_k + dt v_k, v_k]                    (state x = [p, last input])
         |v_k|^2 <= v_body^2                               (speed bound)
         |p_{k+1} - o_l|^2 >= (r_l + rho_m + d_safe + margin)^2 - so_{k,l}   (obstacles within reach)
         |p_{k+1} - q_{n,k+1}|^2 >= (d_group + group_margin)^2 - s_{k,n}   (formations within reach)
         workspace shrunk by the formation radius, so, s >= 0

is solved in **multiple shooting** form: states and inputs of every stage are decision variables,
ordered stage by stage, and every constraint touches one stage only, so the KKT matrix is banded
and fatrop's Riccati-based interior point (`structure_detection="auto"`) exploits it. IPOPT on the
very same NLP stays selectable (``NmpcGains(solver="ipopt")``). Only the obstacles and formations
that come within ``reach`` of the body over the horizon enter its problem (at most L and K, nearest
first); one problem is built per size and cached.

Coordination (sequential distributed MPC): the reference ``ref`` of every body is a *joint*
rollout, over the horizon, of the virtual structure's body law for all formations together (path
following on the visibility-graph paths, push-and-swirl between formations, guards), so the
formations' references already avoid each other and resolve head-on encounters with the shared
rotation sense of the swirl. The NMPCs are then solved in priority order (formation index); each
keeps separation from the others' predicted centroid paths: the plans solved earlier in this
step, the previous plans (shifted one step) of the later ones, and the joint rollout for a
formation without a plan. See ``docs/guidance.md`` for the scheme and its limits.

Warm start: the shifted previous primal and dual solution (fatrop: a smaller initial barrier).
Compute budget: every solve is capped at ``max_iter`` iterations, and the whole step at
``step_budget`` seconds of solver time (off by default: a wall-clock cap makes results depend on
the machine's load); a failed warm solve is retried once from the cold guess while the budget
lasts. A body whose solve fails, is unconverged, or is not attempted because the budget is spent
falls back to the remaining shifted previous plan, and when none is left, to the
virtual-structure body command. The CBF-QP filter certifies whatever comes out.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from typing import Any

import casadi as ca
import numpy as np

from formctl.dynamics import check_poses, wrap_angle
from formctl.errors import ConfigError
from formctl.guidance.virtual_structure import (
    VirtualStructureGains,
    default_track_gain,
    follow_paths,
    group_guard,
    group_push,
    inflated_radii,
    obstacle_guard,
    plan_paths,
    points_along,
    slot_motion,
    track_slots,
)
from formctl.kabsch import kabsch_align
from formctl.world import World

__all__ = ["NmpcGains", "NmpcState", "NmpcGuidance", "BodyNmpc", "points_along", "joint_rollout", "SOLVERS"]

#: NLP solvers of the body problem.
SOLVERS = ("fatrop", "ipopt")

@dataclass(frozen=True)
class NmpcGains:
    """Parameters of the NMPC law.

    Attributes
    ----------
    horizon : int
        Prediction steps H (of the world's dt).
    v_body : float
        Bound of the body speed, m/s.
    q, q_terminal, r_v, r_d : float
        Weights: reference tracking (1/m^2), last point, speed and input change.
    obstacle_margin : float
        Clearance beyond formation radius + d_safe in the obstacle constraint, m.
    group_margin : float
        Clearance beyond d_group in the separation constraint, m.
    slack_weight, obstacle_slack_weight : float
        Exact (L1 + L2) penalties of the separation and obstacle slacks.
    max_obstacles, max_neighbours : int
        The body problem sees at most L obstacles and K other formations: its size does not grow
        with the layout.
    reach : float
        An obstacle (another formation) enters a body's problem when its inflated edge (its
        predicted path at the separation distance) comes within ``reach`` m of the body's reference
        or position over the horizon; the nearest ones first. A body with none solves the smaller
        problem without them (one problem is built per size).
    solver : str
        ``"fatrop"`` (structure-exploiting) or ``"ipopt"`` (same NLP).
    max_iter : int
        Iteration cap of every solve (0: no solve, always the fallback).
    step_budget : float or None
        Solver wall time per control step and environment, s; once spent, the remaining bodies
        take the fallback. ``None``: no cap.
    tol : float
        Solver tolerance.
    solve_every : int
        A formation re-solves its problem every ``solve_every`` steps and follows the shifted
        previous plan in between (move blocking; 1 re-solves every step). It must stay below the
        horizon.
    rollout_stride : int
        The reference rollout evaluates the virtual-structure law every ``rollout_stride`` steps
        and interpolates in between (cost), see `joint_rollout`.
    plan_margin : float
        Path planning clearance, m.
    reference : VirtualStructureGains
        The body law rolled out jointly as the reference (cruise speed, carrot, pushes, guards).
    heading_gain, max_body_rate : float
        Template orientation feedback (1/s) and its bound (rad/s).
    lookahead : float
        Slot-tracking look-ahead, m.
    track_gain : float or None
        Slot-tracking gain (1/s); ``None``: the LQR design.
    park_clearance : float
        A body within half the goal radius of its goal, at rest, with no other formation within
        ``d_group + park_clearance`` (m), is not re-solved (it stays parked).
    stall_speed, stall_steps, unstick_steps, unstick_speed, unstick_zone, yield_retreat : float or int
        Deadlock rule: a body slower than ``stall_speed`` (m/s) for ``stall_steps`` steps, away from
        its goal and within ``d_group + unstick_zone`` (m) of another formation, orbits that
        formation for ``unstick_steps`` steps: its reference gains a tangential velocity of
        ``unstick_speed`` (m/s) in the rotation sense that moves both toward their goals; a body
        that stalls again takes the other sense; at the third stall the lower-priority one backs
        off ``yield_retreat`` (m) along its path (see `NmpcGuidance._deadlock_rule`).
    """

    horizon: int = 15
    v_body: float = 1.0
    q: float = 1.0
    q_terminal: float = 5.0
    r_v: float = 0.02
    r_d: float = 0.5
    obstacle_margin: float = 0.1
    group_margin: float = 0.05
    slack_weight: float = 100.0
    obstacle_slack_weight: float = 1000.0
    max_obstacles: int = 4
    max_neighbours: int = 4
    reach: float = 1.0
    solver: str = "fatrop"
    max_iter: int = 60
    step_budget: float | None = None
    tol: float = 1e-4
    rollout_stride: int = 2
    solve_every: int = 1
    plan_margin: float = 0.35
    reference: VirtualStructureGains = VirtualStructureGains(max_body_speed=1.0)
    heading_gain: float = 0.5
    max_body_rate: float = 0.3
    lookahead: float = 0.2
    track_gain: float | None = None
    park_clearance: float = 1.0
    stall_speed: float = 0.05
    stall_steps: int = 10
    unstick_steps: int = 25
    unstick_speed: float = 0.8
    unstick_zone: float = 1.0
    yield_retreat: float = 3.0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"NmpcGains.{name}: {why}, got {getattr(self, name)!r}")

        if self.solver not in SOLVERS:
            raise bad("solver", f"expected one of {', '.join(SOLVERS)}")
        ints = ("horizon", "max_iter", "max_obstacles", "max_neighbours", "rollout_stride", "stall_steps",
                "unstick_steps", "solve_every")
        for name in ints:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise bad(name, "expected an integer")
        if self.horizon < 2:
            raise bad("horizon", "must be >= 2")
        if self.rollout_stride < 1:
            raise bad("rollout_stride", "must be >= 1")
        if not 1 <= self.solve_every < self.horizon:
            raise bad("solve_every", "must be >= 1 and below the horizon")
        for name in ints[1:]:
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
        if not isinstance(self.reference, VirtualStructureGains):
            raise bad("reference", "expected VirtualStructureGains")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("solver", "reference") or f.name in ints:
                continue
            if v is None and f.name in ("step_budget", "track_gain"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad(f.name, "expected a finite number")
            if v < 0 or (v == 0 and f.name in ("v_body", "tol", "lookahead")):
                raise bad(f.name, "must be positive" if f.name in ("v_body", "tol", "lookahead") else "must be >= 0")


class BodyNmpc:
    """The parametric multiple-shooting NLP of one formation body, built once.

    Decision vector, stage by stage: ``x_0, u_0, x_1, u_1, ..., x_H`` with ``x_k = [p_k, v_{k-1}]``
    (4) and ``u_k = [v_k, so_k (L), s_k (K)]``. Parameters: ``x0 (4)``, ``ref (H, 2)``,
    ``obs (L, 3)`` (centre, inflated radius), ``others (K, H, 2)`` (their centroids at steps
    1..H), ``box (4)`` and the separation distance.

    Parameters
    ----------
    gains : NmpcGains
    n_obstacles, n_others : int
        L and K.
    dt : float
        Step, s.
    solver : str, optional
        Overrides ``gains.solver``.
    """

    NX = 4
    SIDESTEP = 0.05  # m, see `initial_guess`

    def __init__(self, gains: NmpcGains, n_obstacles: int, n_others: int, dt: float, solver: str | None = None) -> None:
        g, h = gains, gains.horizon
        self.gains, self.h, self.n_obs, self.n_oth, self.dt = gains, h, n_obstacles, n_others, dt
        self.solver_name = solver or gains.solver
        if self.solver_name not in SOLVERS:
            raise ConfigError(f"solver: expected one of {', '.join(SOLVERS)}, got {self.solver_name!r}")
        nx, nu = self.NX, 2 + n_obstacles + n_others
        self.nu = nu
        z0 = ca.SX.sym("z0", nx)
        ref = ca.SX.sym("ref", 2, h)
        obs = ca.SX.sym("obs", 3, n_obstacles)
        oth = ca.SX.sym("oth", 2, h * n_others)
        box = ca.SX.sym("box", 4)
        dsep = ca.SX.sym("dsep")
        xs = [ca.SX.sym(f"x{k}", nx) for k in range(h + 1)]
        us = [ca.SX.sym(f"u{k}", nu) for k in range(h)]
        dec, cons, lbg, ubg = [], [], [], []
        cost = 0
        self.stage_ng = []
        for k in range(h):
            x, u = xs[k], us[k]
            dec += [x, u]
            n0 = len(lbg)
            if k == 0:
                cons.append(x - z0)
                lbg += [0.0] * nx
                ubg += [0.0] * nx
            v, so, s = u[:2], u[2 : 2 + n_obstacles], u[2 + n_obstacles :]
            pn = x[:2] + dt * v  # p_{k+1}, written in stage-k variables (linear dynamics)
            cons.append(xs[k + 1] - ca.vertcat(pn, v))  # gap closing
            lbg += [0.0] * nx
            ubg += [0.0] * nx
            cons.append(ca.sumsqr(v))
            lbg.append(-ca.inf)
            ubg.append(g.v_body**2)
            for j in range(n_obstacles):
                cons.append(ca.sumsqr(pn - obs[:2, j]) - obs[2, j] ** 2 + so[j])
                lbg.append(0.0)
                ubg.append(ca.inf)
            for n in range(n_others):
                cons.append(ca.sumsqr(pn - oth[:, n * h + k]) - dsep**2 + s[n])
                lbg.append(0.0)
                ubg.append(ca.inf)
            cons += [pn[0] - box[0], box[1] - pn[0], pn[1] - box[2], box[3] - pn[1]]
            lbg += [0.0] * 4
            ubg += [ca.inf] * 4
            if n_obstacles + n_others:
                cons.append(u[2:])
                lbg += [0.0] * (n_obstacles + n_others)
                ubg += [ca.inf] * (n_obstacles + n_others)
            self.stage_ng.append(len(lbg) - n0)
            cost += (g.q_terminal if k == h - 1 else g.q) * ca.sumsqr(pn - ref[:, k])
            cost += g.r_v * ca.sumsqr(v) + g.r_d * ca.sumsqr(v - x[2:])
            if n_obstacles:
                cost += g.obstacle_slack_weight * (ca.sum1(so) + ca.sumsqr(so))
            if n_others:
                cost += g.slack_weight * (ca.sum1(s) + ca.sumsqr(s))
        dec.append(xs[h])
        x = ca.vertcat(*dec)
        p = ca.vertcat(z0, ca.vec(ref), ca.vec(obs), ca.vec(oth), box, dsep)
        nlp = {"x": x, "f": cost, "g": ca.vertcat(*cons), "p": p}
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self.nx, self.ng = x.shape[0], len(lbg)
        if self.solver_name == "fatrop":
            opts = {
                "expand": True, "print_time": False, "structure_detection": "auto",
                "equality": [bool(a == b) for a, b in zip(lbg, ubg)],
                "fatrop": {"print_level": 0, "max_iter": g.max_iter, "tol": g.tol, "mu_init": 1e-1},
            }
            self.solver = ca.nlpsol("body_nmpc_fatrop", "fatrop", nlp, opts)
            self.solver_warm = ca.nlpsol("body_nmpc_fatrop_warm", "fatrop", nlp,
                                         dict(opts, fatrop=dict(opts["fatrop"], mu_init=1e-2)))
        else:
            opts = {
                "expand": True, "print_time": False,
                "ipopt": {"print_level": 0, "sb": "yes", "max_iter": g.max_iter, "tol": g.tol, "acceptable_tol": 1e-4},
            }
            self.solver = ca.nlpsol("body_nmpc_ipopt", "ipopt", nlp, opts)
            self.solver_warm = ca.nlpsol("body_nmpc_ipopt_warm", "ipopt", nlp, dict(opts, ipopt=dict(
                opts["ipopt"], warm_start_init_point="yes", mu_init=1e-3, warm_start_bound_push=1e-6,
                warm_start_mult_bound_push=1e-6)))
        self.stride = nx + nu
        self._u_index = np.concatenate([k * self.stride + nx + np.arange(2) for k in range(h)])

    def params(self, z0: np.ndarray, ref: np.ndarray, obs: np.ndarray, others: np.ndarray, box: np.ndarray,
               d_sep: float) -> np.ndarray:
        """Pack ``z0 (4,)`` = [p, last v], ``ref (H, 2)``, ``obs (L, 3)``, ``others (K, H, 2)``, ``box (4,)``."""
        return np.concatenate([z0, ref.ravel(), obs.ravel(), np.asarray(others).reshape(-1), box, [d_sep]])

    def initial_guess(self, z0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """A cold start: the states on the reference, inputs its finite differences (slacks 0)."""
        h, nx = self.h, self.NX
        pts = np.vstack([z0[:2], ref])
        vel = np.diff(pts, axis=0) / self.dt
        sp = np.linalg.norm(vel, axis=1, keepdims=True)
        vel = vel * np.minimum(1.0, 0.99 * self.gains.v_body / np.maximum(sp, 1e-9))
        # A small offset to the left of the direction of travel breaks the symmetry of a guess that
        # runs straight through the centre of a circle (zero constraint gradient there).
        d = ref[-1] - z0[:2]
        pts[1:] += self.SIDESTEP * np.array([-d[1], d[0]]) / max(float(np.linalg.norm(d)), 1e-9)
        x = np.zeros(self.nx)
        prev = z0[2:]
        for k in range(h + 1):
            x[k * self.stride : k * self.stride + nx] = np.concatenate([pts[k], prev])
            if k < h:
                x[k * self.stride + nx : k * self.stride + nx + 2] = vel[k]
                prev = vel[k]
        return x

    def shift(self, x: np.ndarray) -> np.ndarray:
        """Shift a primal solution one stage ahead (the last input repeated, its state rolled on)."""
        nx, nu = self.NX, self.nu
        last_u, last_x = x[-nx - nu : -nx], x[-nx:]
        nxt = np.concatenate([last_x[:2] + self.dt * last_u[:2], last_u[:2]])
        return np.concatenate([x[self.stride :], last_u, nxt])

    def shift_duals(self, lam_g: np.ndarray) -> np.ndarray:
        """Shift constraint multipliers one stage ahead (the initial-state block kept)."""
        nx, ng = self.NX, self.stage_ng[1]
        init, rest = lam_g[:nx], lam_g[nx:]
        return np.concatenate([init, rest[ng:], rest[-ng:]])

    def solve(self, p: np.ndarray, x0: np.ndarray | None = None, lam_g: np.ndarray | None = None) -> dict[str, Any]:
        """Solve once; warm (smaller barrier start, multipliers) when ``lam_g`` is given.

        Returns
        -------
        dict
            ``u (H, 2)`` body velocities, ``x``, ``lam_g``, ``success`` (bool), ``status``,
            ``iterations``, ``cost``, ``time`` (wall, s) and ``cpu`` (process time, s).
        """
        t0, c0 = time.perf_counter(), time.process_time()
        x0 = self.initial_guess(p[: self.NX], p[self.NX : self.NX + 2 * self.h].reshape(self.h, 2)) if x0 is None else x0
        args = {"x0": x0, "p": p, "lbg": self.lbg, "ubg": self.ubg}
        if lam_g is not None:
            sol = self.solver_warm(**args, lam_g0=lam_g)
            stats = self.solver_warm.stats()
        else:
            sol = self.solver(**args)
            stats = self.solver.stats()
        x = np.asarray(sol["x"]).ravel()
        status = stats.get("return_status", "")
        ok = bool(stats["success"]) or status == "Solved_To_Acceptable_Level"
        ok = ok and bool(np.isfinite(x).all())
        return {
            "u": x[self._u_index].reshape(self.h, 2), "x": x, "lam_g": np.asarray(sol["lam_g"]).ravel(),
            "success": ok, "status": status, "iterations": int(stats.get("iter_count", -1)), "cost": float(sol["f"]),
            "time": time.perf_counter() - t0, "cpu": time.process_time() - c0,
        }

    def predict(self, z0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Predicted centroids ``(H+1, 2)`` from ``z0`` (position first) under velocities ``u (H, 2)``."""
        return np.vstack([z0[:2], z0[:2] + self.dt * np.cumsum(u, axis=0)])


def joint_rollout(centroid: np.ndarray, paths: np.ndarray, arclength: np.ndarray, progress: np.ndarray,
                  world: World, gains: VirtualStructureGains, steps: int, slow: np.ndarray | None = None,
                  stride: int = 1, extra: np.ndarray | None = None, goto: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """All formations' bodies moved together by the virtual-structure body law for ``steps`` steps.

    The law is evaluated every ``stride`` steps (Euler steps of ``stride * dt``) and the centroids
    in between are interpolated linearly, so the first point is exactly one step of the first
    velocity. Returns the centroids ``(B, M, steps, 2)`` at steps 1..steps and the first velocity
    ``(B, M, 2)`` (the virtual structure's body command; its lag slowdown when ``slow`` ``(B, M)``,
    the divisor of the speed, is given). ``extra`` ``(B, M, 2)`` is added to the law's velocity
    before the guards (the deadlock rule's orbit); where ``goto`` ``(B, M, 2)`` is finite, the
    body heads for that point at the cruise speed instead of its carrot (the rule's back-off).
    """
    radii = inflated_radii(world, gains.guard_margin)
    c, prog = centroid, progress
    knots, first = [centroid], None
    for _ in range(-(-steps // stride)):
        target, prog, remaining = follow_paths(c, paths, arclength, prog, gains.carrot)
        speed = np.minimum(gains.cruise_speed, gains.goal_gain * remaining)
        if goto is not None:
            back = np.isfinite(goto[..., 0])
            target = np.where(back[..., None], goto, target)
            speed = np.where(back, np.minimum(gains.cruise_speed, gains.goal_gain * np.linalg.norm(goto - c, axis=-1)),
                             speed)
        if slow is not None:
            speed = speed / slow
        to = target - c
        v = to / np.maximum(np.linalg.norm(to, axis=-1, keepdims=True), 1e-9) * speed[..., None]
        v = v + group_push(c, world, gains)
        if extra is not None:
            v = v + extra
        v = group_guard(c, v, world, gains.group_margin, gains.guard)
        v = obstacle_guard(c, v, world, radii, gains.guard)
        sp = np.linalg.norm(v, axis=-1, keepdims=True)
        v = v * np.minimum(1.0, gains.max_body_speed / np.maximum(sp, 1e-9))
        first = v if first is None else first
        c = c + stride * world.dt * v
        knots.append(c)
    knots_arr = np.stack(knots, 2)  # (B, M, n + 1, 2) at steps 0, stride, 2 stride, ...
    k = np.arange(1, steps + 1)
    j, frac = k // stride, (k % stride / stride)[:, None]
    j1 = np.minimum(j + 1, knots_arr.shape[2] - 1)
    return knots_arr[:, :, j] * (1 - frac) + knots_arr[:, :, j1] * frac, first


@dataclass
class NmpcState:
    """Internal state for B environments and M formations.

    Attributes
    ----------
    paths, arclength, progress, orientation
        As in `VirtualStructureState`.
    plans : ndarray, shape (B, M, H, 2)
        Last body velocity plans, m/s.
    predicted : ndarray, shape (B, M, H+1, 2)
        Last predicted centroid paths (steps 0..H from when they were made), m.
    warm : list of list of dict or None
        Last solution per environment and formation.
    age : ndarray of int, shape (B, M)
        Steps since the plan in ``plans`` was computed (fallback bookkeeping).
    velocity : ndarray, shape (B, M, 2)
        Last commanded body velocity, m/s.
    solve_times : list of float
        Wall time of every solve, s.
    failures : int
        Solves that failed or were not converged.
    skipped : int
        Bodies not solved because the step budget was spent (or ``max_iter = 0``).
    fallbacks : ndarray of int, shape (2,)
        Steps served by the shifted plan and by the virtual-structure command.
    stall : ndarray of int, shape (B, M)
        Consecutive stalled steps (deadlock rule).
    orbit : ndarray, shape (B, M, 8)
        Deadlock rule: steps left, the orbit velocity (m/s) added to the reference, the sense of the
        last orbit (+-1), the tries so far (both 0 once the body moves again), the point it backs
        off to (m; NaN when not yielding) and the formation it yields to.
    """

    paths: np.ndarray
    arclength: np.ndarray
    progress: np.ndarray
    orientation: np.ndarray
    plans: np.ndarray
    predicted: np.ndarray
    warm: list
    age: np.ndarray
    velocity: np.ndarray
    solve_times: list = field(default_factory=list)
    failures: int = 0
    skipped: int = 0
    fallbacks: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=np.int64))
    stall: np.ndarray | None = None
    orbit: np.ndarray | None = None


@dataclass
class NmpcGuidance:
    """NMPC formation guidance (see the module docstring).

    Parameters
    ----------
    gains : NmpcGains
    warm_start : bool
        Warm-start each solve from the shifted previous solution.
    """

    gains: NmpcGains = field(default_factory=NmpcGains)
    warm_start: bool = True
    name: str = "nmpc"
    _problems: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.gains, NmpcGains):
            raise ConfigError(f"NmpcGuidance.gains: expected NmpcGains, got {type(self.gains).__name__}")

    def problem(self, n_obs: int, n_oth: int, dt: float, solver: str | None = None) -> BodyNmpc:
        """The (cached) parametric NLP with ``n_obs`` obstacles and ``n_oth`` other formations."""
        key = (n_obs, n_oth, float(dt), solver or self.gains.solver)
        if key not in self._problems:
            self._problems[key] = BodyNmpc(self.gains, n_obs, n_oth, float(dt), key[3])
        return self._problems[key]

    def reset(self, world: World, poses: np.ndarray) -> NmpcState:
        """Plan reference paths and initialise the plans from ``poses`` ``(B, N, 3)``."""
        poses = check_poses(poses, world)
        g = self.gains
        fit = kabsch_align(poses, world.formations)
        paths = plan_paths(world, fit.centroid, g.plan_margin)
        seg = np.linalg.norm(np.diff(paths, axis=-2), axis=-1)
        arc = np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, -1)], -1)
        b, m = fit.angle.shape
        return NmpcState(
            paths=paths, arclength=arc, progress=np.zeros((b, m)), orientation=fit.angle.copy(),
            plans=np.zeros((b, m, g.horizon, 2)), predicted=np.repeat(fit.centroid[:, :, None], g.horizon + 1, 2),
            warm=[[None] * m for _ in range(b)], age=np.full((b, m), g.horizon, dtype=np.int64),
            velocity=np.zeros((b, m, 2)), stall=np.zeros((b, m), dtype=np.int64), orbit=self._no_rule(b, m),
        )

    def command(self, poses: np.ndarray, world: World, state: NmpcState) -> tuple[np.ndarray, NmpcState]:
        """Proposed controls ``(B, N, 2)`` (m/s, rad/s) and the next state."""
        poses = check_poses(poses, world)
        g, h = self.gains, self.gains.horizon
        fit = kabsch_align(poses, world.formations)
        c = fit.centroid
        b_n, m_n = c.shape[:2]
        lag = np.sqrt(((poses[..., :2] - fit.slots) ** 2).sum(-1))
        slow = 1.0 + g.reference.lag_slowdown * (lag[:, :, None] * world.formations.onehot).max(1)
        stall, orbit = self._deadlock_rule(c, world, state)
        extra = orbit[..., 1:3] if (orbit[..., 0] > 0).any() else None
        goto = orbit[..., 5:7] if np.isfinite(orbit[..., 5]).any() else None
        ref, vs_velocity = joint_rollout(c, state.paths, state.arclength, state.progress, world, g.reference, h, slow,
                                         g.rollout_stride, extra, goto)
        _, progress, _ = follow_paths(c, state.paths, state.arclength, state.progress, g.reference.carrot)
        # Everyone's prediction at steps 1..H: the previous plans shifted one step; the joint
        # rollout for a formation without a live plan. Overwritten as this step's plans come in.
        # (A plan solved ``age`` steps ago is followed for ``solve_every`` steps: shift it by age + 1.)
        idx = np.minimum(np.minimum(state.age, h)[..., None] + 2 + np.arange(h), h)  # (B, M, H)
        shifted = np.take_along_axis(state.predicted, idx[..., None], axis=2)
        live = (state.age < g.solve_every)[..., None, None]
        pred = np.where(live, shifted, ref)
        rho = world.formations.radius()
        inflate = rho[:, None] + world.d_safe + g.obstacle_margin  # (M, 1)
        xmin, xmax, ymin, ymax = world.workspace
        dist = np.linalg.norm(c[:, :, None] - c[:, None], axis=-1) + np.where(np.eye(m_n, dtype=bool), np.inf, 0.0)
        near = dist < world.d_group + g.park_clearance
        parked = ((np.linalg.norm(c - world.goals, axis=-1) < 0.5 * world.goal_radius)
                  & (np.linalg.norm(state.velocity, axis=-1) < 1e-2) & ~near.any(-1))
        obs_gap = self._obstacle_gaps(world, c, ref, inflate)  # (B, M, L)
        body = np.zeros((b_n, m_n, 2))
        new_plans, new_pred, age = state.plans.copy(), state.predicted.copy(), state.age + 1
        d_sep = world.d_group + g.group_margin
        for b in range(b_n):  # one NLP per environment and formation is inherent to NMPC
            spent = 0.0
            obs_b = world.obstacles[b]
            for m in range(m_n):  # priority order: earlier formations publish their new plans first
                if parked[b, m]:
                    new_plans[b, m], new_pred[b, m], age[b, m] = 0.0, c[b, m], 0
                    pred[b, m] = c[b, m]
                    state.warm[b][m] = None
                    continue
                if age[b, m] < g.solve_every and state.warm[b][m] is not None:  # move blocking: keep the plan
                    body[b, m] = state.plans[b, m, age[b, m]]
                    continue
                budget_left = g.step_budget is None or spent < g.step_budget
                sol = None
                if g.max_iter > 0 and budget_left:
                    z0 = np.concatenate([c[b, m], state.velocity[b, m]])
                    o = self._relevant_obstacles(obs_b, obs_gap[b, m], inflate[m, 0], g.reach, g.max_obstacles)
                    others = self._relevant_others(pred[b], c[b], ref[b, m], m, d_sep + g.reach, g.max_neighbours)
                    n_obs, n_oth = len(o), len(others)
                    prob = self.problem(n_obs, n_oth, world.dt)
                    box = np.array([xmin + rho[m], xmax - rho[m], ymin + rho[m], ymax - rho[m]])
                    p = prob.params(z0, ref[b, m], o, others, box, d_sep)
                    w = state.warm[b][m] if self.warm_start else None
                    if w is not None and w["key"] == (n_obs, n_oth):
                        sol = prob.solve(p, prob.shift(w["x"]), prob.shift_duals(w["lam_g"]))
                        if not sol["success"] and (g.step_budget is None or spent + sol["time"] < g.step_budget):
                            spent += sol["time"]  # a failed warm start is retried once from the cold guess
                            state.failures += 1
                            sol = prob.solve(p)
                    else:
                        sol = prob.solve(p)
                    spent += sol["time"]
                    state.solve_times.append(sol["time"])
                    if not sol["success"]:
                        state.failures += 1
                else:
                    state.skipped += 1
                if sol is not None and sol["success"]:
                    new_plans[b, m], age[b, m] = sol["u"], 0
                    new_pred[b, m] = prob.predict(z0, sol["u"])
                    pred[b, m] = new_pred[b, m, 1:]
                    state.warm[b][m] = dict(sol, key=(n_obs, n_oth))
                    body[b, m] = sol["u"][0]
                    continue
                state.warm[b][m] = None
                if age[b, m] < h:  # fallback 1: the next input of the shifted previous plan
                    body[b, m] = state.plans[b, m, age[b, m]]
                    state.fallbacks[0] += 1
                else:  # fallback 2: the virtual-structure body command
                    body[b, m] = vs_velocity[b, m]
                    new_pred[b, m] = np.vstack([c[b, m], ref[b, m]])
                    pred[b, m] = ref[b, m]
                    state.fallbacks[1] += 1
        rate = np.clip(g.heading_gain * wrap_angle(state.orientation - fit.angle), -g.max_body_rate, g.max_body_rate)
        gain = g.track_gain if g.track_gain is not None else default_track_gain(float(world.dt), float(g.lookahead))
        u = track_slots(poses, fit.slots, slot_motion(fit, world, body, rate), gain, g.lookahead, world.v_max,
                        world.omega_max, g.reference.align_speed)
        nxt = NmpcState(
            paths=state.paths, arclength=state.arclength, progress=progress, orientation=state.orientation,
            plans=new_plans, predicted=new_pred, warm=state.warm, age=age, velocity=body,
            solve_times=state.solve_times, failures=state.failures, skipped=state.skipped, fallbacks=state.fallbacks,
            stall=stall, orbit=orbit,
        )
        return u, nxt

    def _deadlock_rule(self, c: np.ndarray, world: World, state: NmpcState) -> tuple[np.ndarray, np.ndarray]:
        """Update the stall counters and the deadlock rule in force, ``(B, M)`` and ``(B, M, 8)``.

        A body stalled near another formation first orbits it: tangential velocity
        ``unstick_speed`` about the nearest formation, in the sense ``s`` that moves both toward
        their goals (``s = sign(t . (g_m - g_n))``, ``t`` the tangent, ``g`` the unit directions
        to their carrots), the same sense for both members of the pair; if it stalls again, the
        other sense; after that the lower-priority body (higher index) of the pair backs off
        ``yield_retreat`` along its own path (known free) while the other keeps its course, and
        keeps backing off while that one is near and not yet at its goal.
        """
        g = self.gains
        b_n, m_n = c.shape[:2]
        stall = np.zeros((b_n, m_n), dtype=np.int64) if state.stall is None else state.stall
        orbit = self._no_rule(b_n, m_n) if state.orbit is None else state.orbit.copy()
        rows = np.arange(b_n)[:, None]
        # A yielding body keeps backing off while the one it yields to is near and on its way.
        yielding = np.isfinite(orbit[..., 5])
        if yielding.any():
            other = np.where(yielding, orbit[..., 7], 0).astype(np.int64)
            gap = np.linalg.norm(c - c[rows, other], axis=-1)
            busy = np.linalg.norm(c[rows, other] - world.goals[rows, other], axis=-1) > world.goal_radius
            hold = yielding & busy & (gap < world.d_group + g.unstick_zone + 0.5)
            orbit[..., 0] = np.where(hold, np.maximum(orbit[..., 0], 2), orbit[..., 0])
        orbit[..., 0] = np.maximum(orbit[..., 0] - 1, 0)
        idle = orbit[..., 0] == 0
        orbit[idle, 1:3] = 0.0
        orbit[idle, 5:7] = np.nan
        speed = np.linalg.norm(state.velocity, axis=-1)
        orbit[(speed > 4 * g.stall_speed) & idle, 3:5] = 0.0
        if m_n < 2:
            return stall, orbit
        dist = np.linalg.norm(c[:, :, None] - c[:, None], axis=-1) + np.where(np.eye(m_n, dtype=bool), np.inf, 0.0)
        nearest = dist.argmin(-1)
        near = dist.min(-1) < world.d_group + g.unstick_zone
        away = np.linalg.norm(c - world.goals, axis=-1) > world.goal_radius
        stall = np.where((speed < g.stall_speed) & near & away & idle, stall + 1, 0)
        start = stall >= max(g.stall_steps, 1)
        if not start.any():
            return stall, orbit
        target, _, _ = follow_paths(c, state.paths, state.arclength, state.progress, g.reference.carrot)
        to = target - c
        gdir = to / np.maximum(np.linalg.norm(to, axis=-1, keepdims=True), 1e-9)
        u = c - c[rows, nearest]
        u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-9)
        tangent = np.stack([-u[..., 1], u[..., 0]], -1)
        sense = np.where((tangent * (gdir - gdir[rows, nearest])).sum(-1) >= 0, 1.0, -1.0)
        sense = np.where(orbit[..., 3] != 0, -orbit[..., 3], sense)  # the last orbit did not help
        tries = orbit[..., 4] + start
        spin = start & (tries <= 2)
        back = start & (tries > 2) & (np.arange(m_n)[None] > nearest)  # the lower priority yields
        orbit[start, 0] = g.unstick_steps
        orbit[start, 4] = tries[start]
        orbit[spin, 1:3] = (g.unstick_speed * sense[..., None] * tangent)[spin]
        orbit[spin, 3] = sense[spin]
        if back.any():
            s_back = np.maximum(state.progress - g.yield_retreat, 0.0)[..., None]
            orbit[back, 5:7] = points_along(state.paths, state.arclength, s_back)[:, :, 0][back]
            orbit[back, 7] = nearest[back]
        return np.where(start, 0, stall), orbit

    @staticmethod
    def _no_rule(b: int, m: int) -> np.ndarray:
        """The deadlock rule's state with nothing in force, ``(B, M, 8)``."""
        out = np.zeros((b, m, 8))
        out[..., 5:7] = np.nan
        return out

    @staticmethod
    def _obstacle_gaps(world: World, c: np.ndarray, ref: np.ndarray, inflate: np.ndarray) -> np.ndarray:
        """Closest approach of each body's position and reference to each inflated obstacle edge, ``(B, M, L)`` m."""
        pts = np.concatenate([c[:, :, None], ref], 2)  # (B, M, H+1, 2)
        obs = world.obstacles  # (B, L, 3)
        d = np.linalg.norm(pts[:, :, :, None] - obs[:, None, None, :, :2], axis=-1).min(2)  # (B, M, L)
        return d - obs[:, None, :, 2] - inflate[None, :, :]

    @staticmethod
    def _relevant_obstacles(obs: np.ndarray, gap: np.ndarray, inflate: float, reach: float, n: int) -> np.ndarray:
        """The (at most ``n``) obstacles ``(k, 3)`` within ``reach`` of the body, nearest first, radius inflated."""
        idx = np.argsort(gap, kind="stable")[:n]
        idx = idx[gap[idx] < reach]
        return np.column_stack([obs[idx, :2], obs[idx, 2] + inflate])

    @staticmethod
    def _relevant_others(pred: np.ndarray, c: np.ndarray, ref: np.ndarray, m: int, reach: float, n: int) -> np.ndarray:
        """Predicted paths ``(k, H, 2)`` of the (at most ``n``) formations that come within ``reach`` of body ``m``.

        Closeness: of their predicted path to ``m``'s reference, step by step, or of the centroids now.
        """
        d = np.minimum(np.linalg.norm(pred - ref[None], axis=-1).min(1), np.linalg.norm(c - c[m], axis=1))
        d[m] = np.inf
        idx = np.argsort(d, kind="stable")[:n]
        idx = idx[d[idx] < reach]
        return pred[idx]
