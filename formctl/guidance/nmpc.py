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

from dataclasses import dataclass, field

import numpy as np

from formctl.dynamics import check_poses, wrap_angle
from formctl.errors import ConfigError
from formctl.guidance.nmpc_body import SOLVERS, BodyNmpc, NmpcGains
from formctl.guidance.paths import follow_paths, inflated_radii, plan_paths, points_along
from formctl.guidance.virtual_structure import (
    VirtualStructureGains,
    default_track_gain,
    group_guard,
    group_push,
    obstacle_guard,
    slot_motion,
    track_slots,
)
from formctl.kabsch import kabsch_align
from formctl.world import World

__all__ = ["NmpcGains", "NmpcState", "NmpcGuidance", "BodyNmpc", "joint_rollout", "SOLVERS"]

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
    path_edge : ndarray, shape (B, M, L)
        Clearance of each planned path from each obstacle's edge, m (the planner may thread a
        passage narrower than the formation's disc, `formctl.guidance.paths.SHRINK`).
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
    path_edge: np.ndarray | None = None


def _path_edge(paths: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Clearance of each path ``(B, M, W, 2)`` from each obstacle's edge ``(B, L, 3)``, ``(B, M, L)`` m."""
    a, b = paths[:, :, :-1], paths[:, :, 1:]  # segments (B, M, S, 2)
    ab = b - a
    o = obstacles[:, None, None, :, :2]  # (B, 1, 1, L, 2)
    t = ((o - a[..., None, :]) * ab[..., None, :]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12)[..., None]
    near = a[..., None, :] + np.clip(t, 0.0, 1.0)[..., None] * ab[..., None, :]
    d = np.linalg.norm(near - o, axis=-1).min(2)  # (B, M, L)
    return d - obstacles[:, None, :, 2]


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
            path_edge=_path_edge(paths, world.obstacles),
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
                    o = self._relevant_obstacles(obs_b, obs_gap[b, m], state.path_edge[b, m], inflate[m, 0], world.d_safe,
                                                 g.reach, g.max_obstacles)
                    others = self._relevant_others(pred[b], c[b], ref[b, m], m, d_sep + g.reach, g.max_neighbours)
                    n_obs, n_oth = len(o), len(others)
                    prob = self.problem(n_obs, n_oth, world.dt)
                    box = np.array([xmin + rho[m], xmax - rho[m], ymin + rho[m], ymax - rho[m]])
                    p = prob.params(z0, ref[b, m], o, others, box, d_sep)
                    w = state.warm[b][m] if self.warm_start else None
                    sol = prob.solve_free(p)  # no constraint binds: the exact optimum, no NLP
                    if sol is None and w is not None and w["key"] == (n_obs, n_oth):
                        sol = prob.solve(p, prob.shift(w["x"]), prob.shift_duals(w["lam_g"]))
                        if not sol["success"] and (g.step_budget is None or spent + sol["time"] < g.step_budget):
                            spent += sol["time"]  # a failed warm start is retried once from the cold guess
                            state.failures += 1
                            sol = prob.solve(p)
                    elif sol is None:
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
            stall=stall, orbit=orbit, path_edge=state.path_edge,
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
        # In a crowd (two or more formations near) orbiting one pushes into another: every body that
        # has a higher-priority one near backs off at once, from the nearest of those.
        idx = np.arange(m_n)
        close = dist < world.d_group + g.unstick_zone
        higher = close & (idx[None, None, :] < idx[None, :, None])
        crowd = (close.sum(-1) >= 2) & higher.any(-1)
        nearest = np.where(crowd, np.where(higher, dist, np.inf).argmin(-1), nearest)
        back = start & (((tries > 2) & (idx[None] > nearest)) | crowd)  # the lower priority yields
        spin = start & (tries <= 2) & ~back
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
    def _relevant_obstacles(obs: np.ndarray, gap: np.ndarray, path_edge: np.ndarray, inflate: float, floor: float,
                            reach: float, n: int) -> np.ndarray:
        """The (at most ``n``) obstacles ``(k, 3)`` within ``reach`` of the body, nearest first, radius inflated.

        The inflation is the formation's disc (``inflate``), but never more than the planned path's
        own clearance from that obstacle (less 5 cm) nor less than ``floor``: where the planner
        threaded a passage narrower than the disc (a rigid formation's robots pass where its
        bounding disc does not), the body may follow it; the filter certifies the robots.
        """
        idx = np.argsort(gap, kind="stable")[:n]
        idx = idx[gap[idx] < reach]
        grow = np.clip(path_edge[idx] - 0.05, floor, inflate)
        return np.column_stack([obs[idx, :2], obs[idx, 2] + grow])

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
