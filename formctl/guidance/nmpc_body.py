"""The NMPC gains and body problem: one formation's centroid over the horizon, as a structured NLP.

Multiple shooting with states and inputs stage by stage, so that fatrop can exploit the banded
KKT structure (IPOPT solves the same problem). Built once per (obstacle count, neighbour count,
dt) and re-parameterised every step; see `formctl.guidance.nmpc` for the law that uses it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np

from formctl.errors import ConfigError
from formctl.guidance._nmpc_kernels import free_plan
from formctl.guidance.virtual_structure import VirtualStructureGains

__all__ = ["SOLVERS", "NmpcGains", "BodyNmpc"]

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
        self._weights = np.full(h, g.q)  # tracking weight of each stage (the last one terminal)
        self._weights[-1] = g.q_terminal
        self._free = self._free_solution_maps()
        # Rows of g, stage by stage (see the loop above): [x_0 - z0 (stage 0)], gap (4), speed,
        # obstacles (L), others (K), box (4), slack bounds (L + K when any).
        starts = np.cumsum([0] + self.stage_ng[:-1])
        starts[0] += nx
        self._gap_rows = (starts[:, None] + np.arange(nx)).ravel()
        bounds = starts + nx + 1 + n_obstacles + n_others + 4
        self._obs_slack_rows = (bounds[:, None] + np.arange(n_obstacles)).ravel()
        self._oth_slack_rows = (bounds[:, None] + n_obstacles + np.arange(n_others)).ravel()

    def _free_solution_maps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linear maps of the body problem with every constraint dropped (slacks at zero).

        Per axis the cost is ``sum_k w_k (p0 + dt (L v)_k - ref_k)^2 + r_v |v|^2 + r_d |D v - e0 v_prev|^2``
        (``L`` lower-triangular ones, ``D`` the first difference): its minimiser is
        ``v = G ref - s p0 + c v_prev``; returns ``G (H, H)``, ``s (H,)`` and ``c (H,)``.
        """
        g, h, dt, w = self.gains, self.h, self.dt, self._weights
        low = np.tril(np.ones((h, h)))
        diff = np.eye(h) - np.eye(h, k=-1)
        hess = dt**2 * low.T @ (w[:, None] * low) + g.r_v * np.eye(h) + g.r_d * diff.T @ diff
        gmat = np.linalg.solve(hess, dt * low.T * w[None, :])
        e0 = np.zeros(h)
        e0[0] = g.r_d
        return gmat, gmat.sum(1), np.linalg.solve(hess, e0)

    def solve_free(self, p: np.ndarray) -> dict[str, Any] | None:
        """The exact optimum of the body problem when none of its constraints binds.

        Dropping the speed, box, obstacle and separation rows (slacks at zero) leaves a quadratic
        cost under linear dynamics, whose minimiser is linear in the parameters
        (`_free_solution_maps`). That problem is a relaxation of this one, and the slacks cost
        nothing at zero; so where its minimiser keeps every speed below ``v_body``, every position
        in the box, outside every inflated obstacle and ``d_sep`` from every other formation's
        predicted centroid, it is this problem's global optimum, and no NLP is needed. Returns None
        when a constraint would be violated (then `solve` it).

        Returns
        -------
        dict or None
            As `solve`; ``status`` is ``"closed form"``, ``iterations`` 0, and ``lam_g`` the
            multipliers of this optimum, so a later solve warm-starts from it as from a solved
            plan: every inequality row is inactive but the slacks' bounds ``s >= 0`` (minus the
            slack's unit price), and the dynamics' multipliers ``mu_k = [mu_p, mu_w]`` follow
            backward from ``mu_H = 0``: ``mu_p,k = mu_p,k+1 - 2 q_k (p_k+1 - ref_k)``,
            ``mu_w,k = 2 r_d (v_k - v_k-1)`` (casadi's sign, ``grad f + J_g' lam_g = 0``).
            Compiled (`formctl.guidance._nmpc_kernels.free_plan`).
        """
        t0, c0 = time.perf_counter(), time.process_time()
        g, h = self.gains, self.h
        gmat, s, c = self._free
        v, x, lam = np.empty((h, 2)), np.zeros(self.nx), np.empty(self.ng)
        cost = free_plan(np.ascontiguousarray(p, dtype=float), gmat, s, c, self._weights, h, self.n_obs, self.n_oth,
                         float(self.dt), float(g.v_body), float(g.r_v), float(g.r_d), float(g.obstacle_slack_weight),
                         float(g.slack_weight), self.stride, self._gap_rows, self._obs_slack_rows,
                         self._oth_slack_rows, v, x, lam)
        if cost < 0.0:
            return None
        return {"u": v, "x": x, "lam_g": lam, "success": True, "status": "closed form", "iterations": 0,
                "cost": float(cost), "time": time.perf_counter() - t0, "cpu": time.process_time() - c0}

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
