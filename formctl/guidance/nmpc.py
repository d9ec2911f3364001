"""NMPC formation guidance with casadi: one receding-horizon problem per formation.

Each formation's rigid body is a unicycle ``z = [x, y, psi]`` (centroid and direction of
travel) driven by ``[v, omega]``. Every step, for every environment and formation, the
problem

    min  sum_k q |p_k - ref_k|^2 + r_v v_k^2 + r_w w_k^2 + r_d |u_k - u_{k-1}|^2 + rho (s + s^2)
    s.t. z_{k+1} = unicycle(z_k, u_k)                          (forward Euler, dt)
         -v_reverse <= v_k <= v_body, |omega_k| <= omega_body          (input bounds)
         |p_k - o_l| >= r_l + radius + d_safe + margin - s_l    (inflated obstacles, exact penalty)
         |p_k - q_{n,k}| >= d_group + margin - s_n, s_n >= 0   (other formations' plans, soft)
         workspace shrunk by the formation radius              (hard)

is solved by IPOPT (single shooting over the inputs). ``ref_k`` are points along the
visibility-graph path of `formctl.guidance.virtual_structure` at the cruise speed, so the
NMPC inherits a global route and adds constraint handling and smooth inputs. The problem is
built once per (obstacle count, formation count) as a parametric ``nlpsol`` and
warm-started from the shifted previous solution (primal and dual). The other formations
are predicted by their own previous plans (shifted one step).

Fallback when a solve fails: the remaining shifted previous plan; when none is left, brake
(``v = 0``). Robots then track their slots with the same LQR-designed look-ahead law as the
virtual structure.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from formctl.dynamics import check_poses, wrap_angle
from formctl.guidance.virtual_structure import (
    VirtualStructureGains,
    default_track_gain,
    follow_paths,
    group_push,
    plan_paths,
    points_along,
    slot_motion,
    track_slots,
)
from formctl.kabsch import kabsch_align
from formctl.world import World

__all__ = ["NmpcGains", "NmpcState", "NmpcGuidance", "BodyNmpc", "points_along"]


@dataclass(frozen=True)
class NmpcGains:
    """Parameters of the NMPC law.

    Attributes
    ----------
    horizon : int
        Prediction steps H (of the world's dt).
    cruise_speed : float
        Speed of the reference along the path, m/s.
    v_body, omega_body : float
        Body input bounds, m/s and rad/s.
    v_reverse : float
        Largest backward body speed, m/s.
    q, r_v, r_w, r_d : float
        Weights: reference tracking (1/m^2), speed, turn rate and input change.
    q_terminal : float
        Weight of the last predicted point, 1/m^2.
    obstacle_margin : float
        Clearance beyond formation radius + d_safe in the hard obstacle constraint, m.
    group_margin : float
        Clearance beyond d_group in the soft separation constraint, m.
    slack_weight : float
        ``rho``: penalty on the separation slack (per m^2 of squared distance).
    obstacle_slack_weight : float
        Penalty on the obstacle slack: an exact penalty, so the hard constraint holds
        whenever it can; the slack only keeps the problem feasible when the body starts
        inside its (inflated) margin.
    plan_margin, carrot : float
        Path planning clearance and pure-pursuit look-ahead of the reference, m.
    max_ref_shift : float
        Largest shift of the reference by the inter-formation push, m.
    yield_zone, yield_retreat, yield_goal_radius : float
        A formation within ``d_group + yield_zone`` of a higher-priority one that is farther
        than ``yield_goal_radius`` from its goal aims ``yield_retreat`` back along its path, m.
    yield_speed : float
        Rate at which a yielding formation's progress point moves back along its path, m/s.
    park_clearance : float
        A body within half the goal radius of its goal, at rest, with no other formation
        within ``d_group + park_clearance`` (m), is not re-solved (it stays parked).
    stall_speed, stall_gap : float
        A body whose planned speed is below ``stall_speed`` (m/s) while its mid-horizon
        reference is farther than ``stall_gap`` (m) turns to face that reference.
    heading_gain, max_body_rate : float
        Template orientation feedback (1/s) and its bound (rad/s).
    lookahead : float
        Slot-tracking look-ahead, m.
    track_gain : float or None
        Slot-tracking gain (1/s); ``None``: the LQR design.
    max_iter : int
        IPOPT iteration limit.
    """

    horizon: int = 15
    cruise_speed: float = 0.8
    v_body: float = 1.0
    v_reverse: float = 0.4
    omega_body: float = 1.0
    q: float = 1.0
    r_v: float = 0.05
    r_w: float = 0.05
    r_d: float = 0.5
    q_terminal: float = 5.0
    obstacle_margin: float = 0.1
    group_margin: float = 0.15
    slack_weight: float = 100.0
    obstacle_slack_weight: float = 1000.0
    plan_margin: float = 0.35
    carrot: float = 0.0
    max_ref_shift: float = 1.5
    yield_zone: float = 0.5
    yield_retreat: float = 1.5
    yield_goal_radius: float = 0.5
    yield_speed: float = 0.4
    park_clearance: float = 1.0
    stall_speed: float = 0.05
    stall_gap: float = 0.3
    heading_gain: float = 0.5
    max_body_rate: float = 0.3
    lookahead: float = 0.2
    track_gain: float | None = None
    max_iter: int = 100


class BodyNmpc:
    """The parametric NLP of one formation body, built once.

    Parameters
    ----------
    gains : NmpcGains
    n_obstacles, n_others : int
        Obstacles L and other formations M - 1.
    dt : float
        Step, s.
    """

    def __init__(self, gains: NmpcGains, n_obstacles: int, n_others: int, dt: float) -> None:
        h, g = gains.horizon, gains
        self.gains, self.h, self.n_obs, self.n_oth, self.dt = gains, h, n_obstacles, n_others, dt
        u = ca.SX.sym("u", 2, h)
        # One slack per constraint and step: a single slack over the horizon would let a body that
        # starts inside a margin drift deeper at every later step at no extra cost.
        s = ca.SX.sym("s", n_others * h)
        so = ca.SX.sym("so", n_obstacles * h)
        z0 = ca.SX.sym("z0", 3)
        ref = ca.SX.sym("ref", 2, h)
        obs = ca.SX.sym("obs", 3, n_obstacles)  # x, y, inflated radius
        oth = ca.SX.sym("oth", 2, h * n_others)
        box = ca.SX.sym("box", 4)
        u_prev = ca.SX.sym("u_prev", 2)
        z = z0
        cost = 0
        cons, lbg, ubg = [], [], []
        dsep = ca.SX.sym("dsep")
        last = u_prev
        for k in range(h):
            v, w = u[0, k], u[1, k]
            z = ca.vertcat(z[0] + dt * v * ca.cos(z[2]), z[1] + dt * v * ca.sin(z[2]), z[2] + dt * w)
            e = z[:2] - ref[:, k]
            cost += (g.q_terminal if k == h - 1 else g.q) * ca.sumsqr(e)
            cost += g.r_v * v**2 + g.r_w * w**2 + g.r_d * ca.sumsqr(u[:, k] - last)
            last = u[:, k]
            for j in range(n_obstacles):
                cons.append(ca.sumsqr(z[:2] - obs[:2, j]) - obs[2, j] ** 2 + so[k * n_obstacles + j])
                lbg.append(0.0)
                ubg.append(ca.inf)
            for n in range(n_others):
                cons.append(ca.sumsqr(z[:2] - oth[:, n * h + k]) - dsep**2 + s[k * n_others + n])
                lbg.append(0.0)
                ubg.append(ca.inf)
            cons += [z[0] - box[0], box[1] - z[0], z[1] - box[2], box[3] - z[1]]
            lbg += [0.0] * 4
            ubg += [ca.inf] * 4
        cost += g.slack_weight * (ca.sum1(s) + ca.sumsqr(s)) if n_others else 0
        cost += g.obstacle_slack_weight * (ca.sum1(so) + ca.sumsqr(so)) if n_obstacles else 0
        x = ca.vertcat(ca.vec(u), s, so)
        p = ca.vertcat(z0, ca.vec(ref), ca.vec(obs), ca.vec(oth), box, u_prev, dsep)
        self._rollout = ca.Function("body_rollout", [z0, u], [self._states(z0, u, dt)])
        opts = {
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": g.max_iter,
            "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4, "expand": True,
        }
        self.solver = ca.nlpsol("body_nmpc", "ipopt", {"x": x, "f": cost, "g": ca.vertcat(*cons), "p": p}, opts)
        self.opts_warm = dict(opts, **{"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-3,
                                       "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6})
        self.solver_warm = ca.nlpsol("body_nmpc_warm", "ipopt", {"x": x, "f": cost, "g": ca.vertcat(*cons), "p": p},
                                     self.opts_warm)
        n_slack = (n_others + n_obstacles) * h
        lbx = np.concatenate([np.tile([-g.v_reverse, -g.omega_body], h), np.zeros(n_slack)])
        ubx = np.concatenate([np.tile([g.v_body, g.omega_body], h), np.full(n_slack, np.inf)])
        self.lbx, self.ubx, self.lbg, self.ubg = lbx, ubx, np.array(lbg), np.array(ubg)
        self.nx, self.ng = x.shape[0], len(lbg)

    def shift(self, x: np.ndarray) -> np.ndarray:
        """Shift a decision-variable vector (inputs, separation and obstacle slacks) one step ahead."""
        h, out, start = self.h, [], 0
        for width in (2, self.n_oth, self.n_obs):
            block = x[start : start + width * h]
            out += [block[width:], block[len(block) - width :]]
            start += width * h
        return np.concatenate(out)

    @staticmethod
    def _states(z0: Any, u: Any, dt: float) -> Any:
        zs = [z0]
        z = z0
        for k in range(u.shape[1]):
            z = ca.vertcat(z[0] + dt * u[0, k] * ca.cos(z[2]), z[1] + dt * u[0, k] * ca.sin(z[2]), z[2] + dt * u[1, k])
            zs.append(z)
        return ca.horzcat(*zs)

    def params(self, z0: np.ndarray, ref: np.ndarray, obs: np.ndarray, others: np.ndarray, box: np.ndarray,
               u_prev: np.ndarray, d_sep: float) -> np.ndarray:
        """Pack the parameter vector: ``z0 (3,)``, ``ref (H, 2)``, ``obs (L, 3)``, ``others (M-1, H, 2)``, ``box (4,)``."""
        return np.concatenate([z0, ref.ravel(), obs.ravel(), others.ravel(), box, u_prev, [d_sep]])

    def solve(self, p: np.ndarray, x0: np.ndarray | None = None, lam_x: np.ndarray | None = None,
              lam_g: np.ndarray | None = None) -> dict[str, Any]:
        """Solve once; warm when ``x0`` and the multipliers are given.

        Returns
        -------
        dict
            ``u (H, 2)``, ``x``, ``lam_x``, ``lam_g``, ``success`` (bool), ``time`` (s), ``status``.
        """
        t0 = time.perf_counter()
        if x0 is not None and lam_x is not None and lam_g is not None:
            sol = self.solver_warm(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg,
                                   lam_x0=lam_x, lam_g0=lam_g)
            stats = self.solver_warm.stats()
        else:
            x0 = np.zeros(self.nx) if x0 is None else x0
            sol = self.solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
            stats = self.solver.stats()
        x = np.asarray(sol["x"]).ravel()
        ok = bool(stats["success"]) or stats["return_status"] == "Solved_To_Acceptable_Level"
        return {
            "u": x[: 2 * self.h].reshape(self.h, 2), "x": x, "lam_x": np.asarray(sol["lam_x"]).ravel(),
            "lam_g": np.asarray(sol["lam_g"]).ravel(), "success": ok, "status": stats["return_status"],
            "time": time.perf_counter() - t0,
        }

    def predict(self, z0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Predicted body states ``(H+1, 3)`` from ``z0 (3,)`` under ``u (H, 2)``."""
        return np.asarray(self._rollout(z0, u.T)).T


@dataclass
class NmpcState:
    """Internal state for B environments and M formations.

    Attributes
    ----------
    paths, arclength, progress, orientation
        As in `VirtualStructureState`.
    heading : ndarray, shape (B, M)
        Body direction of travel psi, rad.
    plans : ndarray, shape (B, M, H, 2)
        Last input plans ``[v, omega]``.
    predicted : ndarray, shape (B, M, H+1, 2)
        Last predicted centroid paths, m.
    warm : list of list of dict or None
        Last primal/dual solution per environment and formation.
    age : ndarray of int, shape (B, M)
        Steps since the plan in ``plans`` was computed (fallback bookkeeping).
    solve_times : list of float
        Wall time of every solve, s.
    failures : int
        Number of failed solves so far.
    """

    paths: np.ndarray
    arclength: np.ndarray
    progress: np.ndarray
    orientation: np.ndarray
    heading: np.ndarray
    plans: np.ndarray
    predicted: np.ndarray
    warm: list
    age: np.ndarray
    solve_times: list = field(default_factory=list)
    failures: int = 0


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

    def problem(self, world: World) -> BodyNmpc:
        """The (cached) parametric NLP for ``world``'s obstacle and formation counts."""
        key = (world.obstacles.shape[1], world.formations.n_formations - 1, float(world.dt))
        if key not in self._problems:
            self._problems[key] = BodyNmpc(self.gains, key[0], key[1], key[2])
        return self._problems[key]

    def reset(self, world: World, poses: np.ndarray) -> NmpcState:
        """Plan reference paths and initialise the plans from ``poses`` ``(B, N, 3)``."""
        poses = check_poses(poses, world)
        g = self.gains
        fit = kabsch_align(poses, world.formations)
        paths = plan_paths(world, fit.centroid, g.plan_margin)
        seg = np.linalg.norm(np.diff(paths, axis=-2), axis=-1)
        arc = np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, -1)], -1)
        first = paths[:, :, 1] - paths[:, :, 0]
        heading = np.arctan2(first[..., 1], first[..., 0])
        b, m = fit.angle.shape
        self.problem(world)
        return NmpcState(
            paths=paths, arclength=arc, progress=np.zeros((b, m)), orientation=fit.angle.copy(), heading=heading,
            plans=np.zeros((b, m, g.horizon, 2)), predicted=np.repeat(fit.centroid[:, :, None], g.horizon + 1, 2),
            warm=[[None] * m for _ in range(b)], age=np.full((b, m), g.horizon, dtype=np.int64),
        )

    def command(self, poses: np.ndarray, world: World, state: NmpcState) -> tuple[np.ndarray, NmpcState]:
        """Proposed controls ``(B, N, 2)`` (m/s, rad/s) and the next state."""
        poses = check_poses(poses, world)
        g, h = self.gains, self.gains.horizon
        prob = self.problem(world)
        fit = kabsch_align(poses, world.formations)
        c = fit.centroid
        _, progress, _ = follow_paths(c, state.paths, state.arclength, state.progress, g.carrot)
        s = progress[..., None] + g.cruise_speed * world.dt * np.arange(1, h + 1)
        # Priority rule: a formation near a higher-priority (lower index) one that is still on its
        # way backs off along its own path (known to be free), so pinned pairs cannot deadlock.
        dist = np.linalg.norm(c[:, :, None] - c[:, None], axis=-1)
        moving = np.linalg.norm(c - world.goals, axis=-1) > g.yield_goal_radius
        m_n = c.shape[1]
        higher = np.tril(np.ones((m_n, m_n), dtype=bool), -1)  # [m, n]: n has priority over m
        yielding = (higher & (dist < world.d_group + g.yield_zone) & moving[:, None, :]).any(-1)
        # While yielding, the progress point itself moves back, so the body keeps clearing the way.
        progress = np.where(yielding, np.maximum(state.progress - g.yield_speed * world.dt, 0.0), progress)
        back = np.maximum(progress - g.yield_retreat, 0.0)[..., None] + np.zeros(h)
        s = np.where(yielding[..., None], back, s)
        ref = points_along(state.paths, state.arclength, s)
        # The virtual structure's push-and-swirl between formations bends the reference, so two
        # bodies that meet head on slide past each other instead of waiting on each other forever.
        push = group_push(c, world, VirtualStructureGains(cruise_speed=g.cruise_speed))
        shift = push[:, :, None, :] * (world.dt * np.arange(1, h + 1))[:, None]
        norm = np.linalg.norm(shift, axis=-1, keepdims=True)
        ref = ref + shift * np.minimum(1.0, g.max_ref_shift / np.maximum(norm, 1e-9))
        rho = world.formations.radius()
        obs = world.obstacles.copy()
        inflate = rho[None, :, None] + world.d_safe + g.obstacle_margin  # (1, M, 1)
        xmin, xmax, ymin, ymax = world.workspace
        # Other formations are predicted by their own previous plans, shifted one step.
        pred = np.concatenate([state.predicted[:, :, 2:], np.repeat(state.predicted[:, :, -1:], 2, 2)], 2)
        b_n = c.shape[0]
        # The body's heading is a modelling choice (its robots can turn in place): a body that has
        # stalled with its reference behind it turns to face the reference instead of staying
        # wedged in the saddle point v = 0 of the unicycle model.
        to_ref = ref[:, :, h // 2] - c
        stalled = (np.abs(state.plans[..., 0, 0]) < g.stall_speed) & (np.linalg.norm(to_ref, axis=-1) > g.stall_gap)
        heading = np.where(stalled, np.arctan2(to_ref[..., 1], to_ref[..., 0]), state.heading)
        body = np.zeros((b_n, m_n, 2))
        new_plans = state.plans.copy()
        new_pred = state.predicted.copy()
        age = state.age + 1
        # A body parked on its goal with no formation near needs no solve: it stays put.
        near = dist + np.where(np.eye(m_n, dtype=bool), np.inf, 0.0) < world.d_group + g.park_clearance
        parked = (
            (np.linalg.norm(c - world.goals, axis=-1) < 0.5 * world.goal_radius)
            & (np.abs(state.plans[..., 0, 0]) < 1e-2) & (state.age == 0) & ~near.any(-1)
        )
        for b in range(b_n):  # one NLP per environment and formation is inherent to NMPC
            for m in range(m_n):
                if parked[b, m]:
                    new_plans[b, m] = 0.0
                    new_pred[b, m] = c[b, m]
                    age[b, m] = 0
                    state.warm[b][m] = None
                    continue
                z0 = np.array([c[b, m, 0], c[b, m, 1], heading[b, m]])
                o = np.column_stack([obs[b, :, :2], obs[b, :, 2] + inflate[0, m, 0]])
                others = np.delete(pred[b], m, axis=0)[:, :h]
                box = np.array([xmin + rho[m], xmax - rho[m], ymin + rho[m], ymax - rho[m]])
                u_prev = state.plans[b, m, 0] if state.age[b, m] == 0 else np.zeros(2)
                p = prob.params(z0, ref[b, m], o, others, box, u_prev, world.d_group + g.group_margin)
                w = state.warm[b][m] if self.warm_start else None
                if w is not None:
                    x0 = prob.shift(w["x"])
                    lam_x = prob.shift(w["lam_x"])
                    blk = prob.ng // h
                    lam_g = np.concatenate([w["lam_g"][blk:], w["lam_g"][-blk:]])
                    sol = prob.solve(p, x0, lam_x, lam_g)
                else:
                    sol = prob.solve(p)
                state.solve_times.append(sol["time"])
                if sol["success"]:
                    plan = sol["u"]
                    new_plans[b, m] = plan
                    age[b, m] = 0
                    new_pred[b, m] = prob.predict(z0, plan)[:, :2]
                    state.warm[b][m] = sol
                    u0 = plan[0]
                else:
                    state.failures += 1
                    state.warm[b][m] = None
                    # Fallback: the next input of the shifted previous plan, else brake.
                    u0 = state.plans[b, m, age[b, m]] if age[b, m] < h else np.zeros(2)
                body[b, m] = u0
        v = body[..., 0, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        heading = wrap_angle(heading + world.dt * body[..., 1])
        rate = np.clip(g.heading_gain * wrap_angle(state.orientation - fit.angle), -g.max_body_rate, g.max_body_rate)
        gain = g.track_gain if g.track_gain is not None else default_track_gain(float(world.dt), float(g.lookahead))
        u = track_slots(poses, fit.slots, slot_motion(fit, world, v, rate), gain, g.lookahead, world.v_max,
                        world.omega_max)
        nxt = NmpcState(
            paths=state.paths, arclength=state.arclength, progress=progress, orientation=state.orientation,
            heading=heading, plans=new_plans, predicted=new_pred, warm=state.warm, age=age,
            solve_times=state.solve_times, failures=state.failures,
        )
        return u, nxt
