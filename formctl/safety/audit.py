"""Audit one filtered step from any state, and draw crowded states that break margins.

Used by the property tests and ``benchmarks/bench_fallback.py``: they draw states that
already break some margin but have no physical contact (`unsafe_states`), filter a random
proposal, apply the returned controls with `formctl.dynamics.unicycle_step`, and count with
`audit_step` what the step did (new contacts, barriers left worse than braking would leave
them, bounds).

Physical contact, as the simulator counts it: two robot centres closer than ``d_min``, a
robot centre closer than ``r_l + robot_radius`` to an obstacle centre, or (with workspace rows)
the robot body outside the workspace.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formctl.dynamics import unicycle_step
from formctl.safety.barriers import BarrierParams, barrier_values
from formctl.world import World

__all__ = ["StepAudit", "audit_step", "contact_clearances", "margin_values", "unsafe_states"]


def contact_clearances(poses: np.ndarray, world: World, params: BarrierParams) -> np.ndarray:
    """Every physical clearance ``(B, K)``, metres, negative in contact: robot pairs (``d - d_min``),
    robot bodies to obstacles (``d - r_l - robot_radius``) and, with ``params.workspace``, the body
    to the four workspace sides."""
    exact = BarrierParams(gamma=params.gamma, buffer=0.0, workspace=params.workspace)
    hv = barrier_values(poses, world, exact)
    b = poses.shape[0]
    parts = [hv["pair"], hv["obstacle"].reshape(b, -1) + world.d_safe - world.robot_radius]
    if params.workspace:
        parts.append(hv["workspace"].reshape(b, -1))
    return np.concatenate(parts, axis=1)


def margin_values(poses: np.ndarray, world: World, params: BarrierParams) -> np.ndarray:
    """Every barrier of the filter ``(B, K)`` (pair, obstacle, group, workspace), metres."""
    hv = barrier_values(poses, world, params)
    b = poses.shape[0]
    return np.concatenate([hv[k].reshape(b, -1) for k in ("pair", "obstacle", "group", "workspace") if k in hv], axis=1)


@dataclass(frozen=True)
class StepAudit:
    """What one filtered step did, per environment ``(B,)``.

    Attributes
    ----------
    new_contacts : ndarray of int
        Clearances non-negative before the step and negative after it.
    worse : ndarray of int
        Barriers negative before the step and lower after it than braking (which keeps every
        position) would leave them, beyond ``tol``.
    cbf_broken : ndarray of int
        Barriers non-negative before the step that break ``h_{k+1} >= (1 - gamma) h_k`` or
        ``h_{k+1} >= 0`` beyond ``tol``.
    out_of_bounds : ndarray of int
        Robots whose returned ``|v| > v_max`` or ``|omega| > omega_max``.
    worst_before, worst_after : ndarray
        Lowest barrier value before and after the step, metres.
    """

    new_contacts: np.ndarray
    worse: np.ndarray
    cbf_broken: np.ndarray
    out_of_bounds: np.ndarray
    worst_before: np.ndarray
    worst_after: np.ndarray


def audit_step(poses: np.ndarray, controls: np.ndarray, world: World, params: BarrierParams,
               tol: float = 1e-6) -> StepAudit:
    """Apply ``controls (B, N, 2)`` at ``poses (B, N, 3)`` for one step of ``world.dt`` and count
    what it did (see `StepAudit`); barriers and margins from ``params``."""
    nxt = unicycle_step(poses, controls, world.dt)
    c0, c1 = contact_clearances(poses, world, params), contact_clearances(nxt, world, params)
    h0, h1 = margin_values(poses, world, params), margin_values(nxt, world, params)
    bad = h0 < 0.0
    bounds = (np.abs(controls[..., 0]) > world.v_max + 1e-9) | (np.abs(controls[..., 1]) > world.omega_max + 1e-9)
    return StepAudit(
        new_contacts=((c0 >= 0.0) & (c1 < 0.0)).sum(-1),
        worse=(bad & (h1 < h0 - tol)).sum(-1),
        cbf_broken=(~bad & ((h1 < (1.0 - params.gamma) * h0 - tol) | (h1 < -tol))).sum(-1),
        out_of_bounds=bounds.sum(-1),
        worst_before=h0.min(-1),
        worst_after=h1.min(-1),
    )


def unsafe_states(world: World, rng: np.random.Generator, params: BarrierParams, spread: float = 0.35,
                  near_obstacle: float = 0.5, tries: int = 200) -> np.ndarray:
    """Crowded poses ``(B, N, 3)``, one per environment of ``world``, that break at least one margin
    of ``params`` but have no physical contact (`contact_clearances` all >= 0).

    Robots are scattered by ``spread`` (m, normal) around their start poses with uniform headings;
    in a fraction ``near_obstacle`` of the environments one to three robots are put just outside a
    random obstacle's body, inside its margin. Robots in contact are redrawn, and environments
    without a broken margin are drawn again (at most ``tries`` rounds).
    """
    b, n = world.start.shape[:2]
    out = np.empty((b, n, 3))
    todo = np.arange(b)
    for _ in range(tries):
        w = world.take(todo) if len(todo) < b else world
        p = _draw(w, rng, spread, near_obstacle)
        for _ in range(tries):
            hit = _robots_in_contact(p, w, params)
            if not hit.any():
                break
            k = int(hit.sum())
            p[hit] = np.concatenate([w.start[hit][:, :2] + rng.normal(0.0, spread, (k, 2)),
                                     rng.uniform(-np.pi, np.pi, (k, 1))], axis=1)
        ok = ~_robots_in_contact(p, w, params).any(-1) & (margin_values(p, w, params) < 0.0).any(-1)
        out[todo[ok]] = p[ok]
        todo = todo[~ok]
        if not len(todo):
            return out
    raise RuntimeError(f"unsafe_states: no contact-free unsafe state found for {len(todo)} environments")


def _draw(world: World, rng: np.random.Generator, spread: float, near_obstacle: float) -> np.ndarray:
    b, n = world.start.shape[:2]
    p = world.start.copy()
    p[..., :2] += rng.normal(0.0, spread, (b, n, 2))
    p[..., 2] = rng.uniform(-np.pi, np.pi, (b, n))
    n_obs = world.obstacles.shape[1]
    if n_obs:
        for e in np.flatnonzero(rng.random(b) < near_obstacle):
            ox, oy, r = world.obstacles[e, rng.integers(n_obs)]
            for i in rng.choice(n, size=rng.integers(1, 4), replace=False):
                phi = rng.uniform(-np.pi, np.pi)
                d = r + world.robot_radius + rng.uniform(0.0, world.d_safe)
                p[e, i, :2] = [ox + d * np.cos(phi), oy + d * np.sin(phi)]
    return p


def _robots_in_contact(poses: np.ndarray, world: World, params: BarrierParams) -> np.ndarray:
    """``(B, N)``: robots in some physical contact."""
    b, n = poses.shape[:2]
    iu = np.triu_indices(n, 1)
    c = contact_clearances(poses, world, params)
    n_pair, n_obs = len(iu[0]), n * world.obstacles.shape[1]
    hit = np.zeros((b, n), dtype=bool)
    pair = c[:, :n_pair] < 0.0
    for k in range(n_pair):
        hit[:, iu[0][k]] |= pair[:, k]
        hit[:, iu[1][k]] |= pair[:, k]
    hit |= (c[:, n_pair:n_pair + n_obs] < 0.0).reshape(b, n, -1).any(-1)
    if c.shape[1] > n_pair + n_obs:
        hit |= (c[:, n_pair + n_obs:] < 0.0).reshape(b, n, 4).any(-1)
    return hit
