"""Virtual-structure formation guidance: a rigid body per formation, slot tracking per robot.

Each formation is a rigid body: its centroid and orientation are the Kabsch frame of the
robots (the same frame the projection uses), so when tracking is good the projection has
nothing left to do. Per step:

1. **Body motion.** The centroid follows a path planned at reset on the visibility graph of
   the obstacles inflated by the formation's radius, ``d_safe`` and a planning margin
   (`plan_paths`): a pure-pursuit carrot along the path at the cruise speed, slowing
   linearly near the goal. Formations closer than ``d_group + group_influence`` push each
   other apart with a repulsive and a swirling (90 degrees rotated) term, so two formations
   meeting head on pass each other instead of stalling; near an inflated obstacle the
   inward part of the body velocity is removed. The body slows when its robots lag their
   slots (formation feedback). The orientation is steered back to its start value.
2. **Slot tracking.** Every robot tracks its slot (moving with the body velocity and
   rotation) with the look-ahead feedback linearisation of `formctl.guidance.design`; the
   gain comes from the discrete LQR design there, not from hand tuning.

Vectorised over environments, formations and robots; the only loop is the path search at
reset (one small graph search per environment and formation).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from formctl.dynamics import THETA, check_poses, wrap_angle
from formctl.guidance.design import TrackingDesign
from formctl.guidance.paths import (
    follow_paths,
    inflated_radii,
    plan_paths,
    replan_one,
)
from formctl.kabsch import KabschFit, kabsch_align
from formctl.world import World

__all__ = [
    "VirtualStructureGains",
    "VirtualStructureState",
    "VirtualStructureGuidance",
    "track_slots",
    "default_track_gain",
    "resolve_deadlocks",
]


@lru_cache(maxsize=8)
def default_track_gain(dt: float = 0.2, lookahead: float = 0.2) -> float:
    """LQR slot-tracking gain (1/s) of `design_tracking_gains` for this step and look-ahead."""
    from formctl.guidance.design import DEFAULT_DESIGN, design_tracking_gains

    opts = {**DEFAULT_DESIGN, "dt": dt, "lookahead": lookahead}
    return design_tracking_gains(**opts).gain


@dataclass(frozen=True)
class VirtualStructureGains:
    """Parameters of the virtual-structure law.

    Attributes
    ----------
    cruise_speed : float
        Body speed along the path, m/s (leaves ``v_max - cruise_speed`` for tracking).
    goal_gain : float
        Within ``cruise_speed / goal_gain`` of the goal the body speed falls linearly, 1/s.
    carrot : float
        Pure-pursuit look-ahead along the path, m.
    plan_margin : float
        Extra clearance of the planned centroid path beyond formation radius + d_safe, m.
    guard : float
        Width of the zone outside an inflated obstacle (or ``d_group + group_margin``) where
        inward body motion is removed, m.
    guard_margin : float
        Clearance beyond formation radius + d_safe at which inward body motion is fully removed, m.
    group_influence : float
        Formations closer than ``d_group + group_influence`` push each other, m.
    group_margin : float
        Formations closer than ``d_group + group_margin`` may not approach further, m.
    k_group : float
        Push speed at ``d_group``, as a fraction of ``cruise_speed``.
    swirl : float
        Ratio of the tangential to the radial part of the push (shared rotation sense).
    lag_slowdown : float
        Body speed is divided by ``1 + lag_slowdown * max slot error`` (1/m).
    max_body_speed : float
        Bound of the body speed after the pushes, m/s (below v_max, leaving room to track).
    heading_gain : float
        Orientation feedback toward the start orientation, 1/s.
    max_body_rate : float
        Bound of the body rotation rate, rad/s.
    lookahead : float
        Look-ahead distance of the tracking law, m.
    track_gain : float or None
        Slot-tracking gain, 1/s; ``None`` takes the LQR design (`default_track_gain`).
    align_speed : float
        Below this slot speed the reference heading blends into the robot's own, m/s.
    deadlock_window : int
        Steps without ``deadlock_progress`` of progress (a formation short of its goal) after
        which deadlock resolution acts on it (`resolve_deadlocks`); 0 switches it off. The
        default (150 steps, 30 s at dt = 0.2 s) lies beyond the episodes that never stall.
    deadlock_progress : float
        Decrease of the best remaining path length that counts as progress, m.
    deadlock_hold : int
        Steps a lower-priority formation yields once a deadlock is detected.
    replan_margin : float
        Planning margin of the re-plan of a stalled formation that nothing blocks, m.
    """

    cruise_speed: float = 0.8
    goal_gain: float = 1.0
    carrot: float = 1.2
    plan_margin: float = 0.35
    guard: float = 0.6
    guard_margin: float = 0.1
    group_influence: float = 0.45
    group_margin: float = 0.1
    k_group: float = 1.5
    swirl: float = 1.0
    lag_slowdown: float = 4.0
    max_body_speed: float = 1.2
    heading_gain: float = 0.5
    max_body_rate: float = 0.3
    lookahead: float = 0.2
    track_gain: float | None = None
    align_speed: float = 0.05
    deadlock_window: int = 150
    deadlock_progress: float = 0.25
    deadlock_hold: int = 50
    replan_margin: float = 0.0


@dataclass
class VirtualStructureState:
    """Internal state of the law for B environments and M formations.

    Attributes
    ----------
    paths : ndarray, shape (B, M, W, 2)
        Planned centroid waypoints (padded by repeating the goal), m.
    arclength : ndarray, shape (B, M, W)
        Cumulative path length at each waypoint, m.
    progress : ndarray, shape (B, M)
        Arc length reached so far (never decreases), m.
    orientation : ndarray, shape (B, M)
        Reference orientation of each template, rad.
    body_velocity : ndarray, shape (B, M, 2)
        Last commanded centroid velocity, m/s.
    best_remaining : ndarray, shape (B, M), optional
        Smallest remaining path length seen since the last progress reset, m (deadlock detection).
    stall : ndarray of int, shape (B, M), optional
        Steps since the remaining length last fell by ``deadlock_progress``.
    hold : ndarray of int, shape (B, M), optional
        Steps left of yielding (0: the formation follows its path).

    The three deadlock fields default to ``None`` (fresh counters on the next command).
    """

    paths: np.ndarray
    arclength: np.ndarray
    progress: np.ndarray
    orientation: np.ndarray
    body_velocity: np.ndarray
    best_remaining: np.ndarray | None = None
    stall: np.ndarray | None = None
    hold: np.ndarray | None = None


def track_slots(
    poses: np.ndarray,
    slots: np.ndarray,
    slot_velocity: np.ndarray,
    gain: float,
    lookahead: float,
    v_max: float,
    omega_max: float,
    align_speed: float = 0.05,
) -> np.ndarray:
    """Look-ahead feedback linearisation: every robot tracks its moving slot.

    Parameters
    ----------
    poses : ndarray, shape (B, N, 3)
    slots : ndarray, shape (B, N, 2)
        Slot positions, m.
    slot_velocity : ndarray, shape (B, N, 2)
        Slot velocities, m/s (the feed-forward).
    gain : float
        Feedback gain on the look-ahead point error, 1/s.
    lookahead : float
        Look-ahead distance, m.
    v_max, omega_max : float
        Input bounds (m/s, rad/s).
    align_speed : float
        Slot speed below which the reference heading blends into the robot's own, m/s.

    Returns
    -------
    ndarray, shape (B, N, 2)
        ``[v, omega]``, clipped to the bounds.
    """
    th = poses[..., THETA]
    head = np.stack([np.cos(th), np.sin(th)], -1)
    # Reference heading: the slot's direction of travel, or the robot's own when the slot rests.
    d = slot_velocity + align_speed * head
    ref_head = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    err = poses[..., :2] + lookahead * head - (slots + lookahead * ref_head)
    up = slot_velocity - gain * err
    u = np.empty(poses.shape[:-1] + (2,))
    u[..., 0] = np.clip((head * up).sum(-1), -v_max, v_max)
    u[..., 1] = np.clip((head[..., 0] * up[..., 1] - head[..., 1] * up[..., 0]) / lookahead, -omega_max, omega_max)
    return u


def slot_motion(fit: KabschFit, world: World, body_velocity: np.ndarray, body_rate: np.ndarray) -> np.ndarray:
    """Velocity of every slot of rigid bodies moving at ``(B, M, 2)`` m/s and turning at ``(B, M)`` rad/s."""
    g = world.group
    rel = fit.slots - fit.centroid[:, g]
    rot = np.stack([-rel[..., 1], rel[..., 0]], -1)
    return body_velocity[:, g] + body_rate[:, g, None] * rot


def group_push(centroid: np.ndarray, world: World, gains: VirtualStructureGains) -> np.ndarray:
    """Repulsive-plus-swirl velocity between formations, ``(B, M, 2)`` m/s."""
    m = centroid.shape[1]
    if m < 2:
        return np.zeros_like(centroid)
    diff = centroid[:, :, None, :] - centroid[:, None, :, :]
    dist = np.linalg.norm(diff, axis=-1)
    dist[:, np.arange(m), np.arange(m)] = np.inf
    unit = diff / np.maximum(dist, 1e-9)[..., None]
    reach = world.d_group + gains.group_influence
    mag = np.clip((reach - dist) / gains.group_influence, 0.0, None) * gains.k_group * gains.cruise_speed
    swirl = np.stack([-unit[..., 1], unit[..., 0]], -1)
    return (mag[..., None] * (unit + gains.swirl * swirl)).sum(2)


def group_guard(centroid: np.ndarray, velocity: np.ndarray, world: World, margin: float, guard: float) -> np.ndarray:
    """Remove each formation's velocity toward formations nearer than ``d_group + margin + guard``, ``(B, M, 2)``.

    Each formation takes away its own closing component (weight 1 within ``d_group + margin``),
    so the pair cannot close in further; the swirl of `group_push` keeps them sliding past.
    """
    m = centroid.shape[1]
    if m < 2:
        return velocity
    diff = centroid[:, :, None, :] - centroid[:, None, :, :]
    dist = np.linalg.norm(diff, axis=-1)
    dist[:, np.arange(m), np.arange(m)] = np.inf
    normal = diff / np.maximum(dist, 1e-9)[..., None]
    wgt = np.clip(1.0 - (dist - world.d_group - margin) / guard, 0.0, 1.0)
    inward = np.minimum((velocity[:, :, None, :] * normal).sum(-1), 0.0)
    return velocity - ((wgt * inward)[..., None] * normal).sum(2)


def obstacle_guard(centroid: np.ndarray, velocity: np.ndarray, world: World, radii: np.ndarray, guard: float) -> np.ndarray:
    """Remove the inward part of the body velocity near inflated obstacles, ``(B, M, 2)`` m/s."""
    if world.obstacles.shape[1] == 0:
        return velocity
    diff = centroid[:, :, None, :] - world.obstacles[:, None, :, :2]
    dist = np.linalg.norm(diff, axis=-1)
    normal = diff / np.maximum(dist, 1e-9)[..., None]
    # Weight 1 at (and inside) the inflated boundary, 0 at the guard distance.
    wgt = np.clip(1.0 - (dist - radii) / guard, 0.0, 1.0)
    for k in range(world.obstacles.shape[1]):  # L is small (obstacles, not robots); sequential keeps each cut exact
        inward = np.minimum((velocity * normal[:, :, k]).sum(-1), 0.0)
        velocity = velocity - (wgt[..., k] * inward)[..., None] * normal[:, :, k]
    return velocity


def _set_path(state: VirtualStructureState, b: int, m: int, path: np.ndarray) -> VirtualStructureState:
    """``state`` with formation ``(b, m)``'s path replaced (progress 0), every path padded to a common length."""
    paths, w = state.paths, state.paths.shape[-2]
    if len(path) > w:
        paths = np.concatenate([paths, np.repeat(paths[..., -1:, :], len(path) - w, axis=-2)], axis=-2)
    else:
        paths = paths.copy()
    paths[b, m, : len(path)] = path
    paths[b, m, len(path):] = path[-1]
    seg = np.linalg.norm(np.diff(paths, axis=-2), axis=-1)
    arc = np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, -1)], -1)
    progress = state.progress.copy()
    progress[b, m] = 0.0
    return VirtualStructureState(paths, arc, progress, state.orientation, state.body_velocity,
                                 state.best_remaining, state.stall, state.hold)


def resolve_deadlocks(
    centroid: np.ndarray, velocity: np.ndarray, remaining: np.ndarray, world: World, gains: VirtualStructureGains,
    state: VirtualStructureState,
) -> tuple[np.ndarray, VirtualStructureState]:
    """Detect stalled formations and break the symmetry; body velocity ``(B, M, 2)`` and the next state.

    A formation short of its goal (``remaining > goal_radius``) whose best remaining path length has
    not fallen by ``deadlock_progress`` for ``deadlock_window`` steps is *stalled*. Then:

    * **Priority.** Every pair of a stalled formation and a neighbour within
      ``d_group + group_influence + guard`` (centroids) is ranked: the formation with less path
      left keeps right of way (ties: the lower index), the other *yields* for ``deadlock_hold``
      steps: it leaves its path, moving away from the neighbours that outrank it with a
      right-hand bias (90 degrees clockwise of the way to its goal), its approach toward any
      formation still removed by `group_guard` and toward obstacles by `obstacle_guard`.
    * **Re-plan.** A stalled formation with no neighbour in reach (blocked by the obstacles, e.g.
      a path the planner could not find at ``plan_margin``) re-plans from where it stands at
      ``replan_margin``.

    The counters restart after a yield or a re-plan. Only the guidance changes: the filter and the
    projection certify every step as before.
    """
    g = gains
    shape = remaining.shape
    best = np.full(shape, np.inf) if state.best_remaining is None else state.best_remaining
    stall = np.zeros(shape, dtype=np.int64) if state.stall is None else state.stall
    hold = np.zeros(shape, dtype=np.int64) if state.hold is None else state.hold
    short = remaining > world.goal_radius
    improved = remaining < best - g.deadlock_progress
    best = np.where(improved | ~short, remaining, best)
    stall = np.where(improved | ~short | (hold > 0), 0, stall + 1)
    hold = np.maximum(hold - 1, 0)
    stalled = short & (stall >= g.deadlock_window)
    m = shape[1]
    if stalled.any() and m > 1:
        dist = np.linalg.norm(centroid[:, :, None] - centroid[:, None], axis=-1)
        dist[:, np.arange(m), np.arange(m)] = np.inf
        near = dist < world.d_group + g.group_influence + g.guard
        idx = np.arange(m)
        # outranks[b, i, j]: i keeps right of way over j (less path left; ties: lower index).
        outranks = (remaining[:, :, None] < remaining[:, None, :]) | (
            (remaining[:, :, None] == remaining[:, None, :]) & (idx[:, None] < idx[None, :]))
        pair = near & (stalled[:, :, None] | stalled[:, None, :])
        yields = (pair & outranks.transpose(0, 2, 1)).any(-1) & short
        hold = np.where(yields & (hold == 0), g.deadlock_hold, hold)
    else:
        near = np.zeros(shape + (m,), dtype=bool)
    alone = stalled & ~near.any(-1) & (hold == 0)
    nxt = VirtualStructureState(state.paths, state.arclength, state.progress, state.orientation, velocity,
                                best, stall, hold)
    for b, j in zip(*np.nonzero(alone)):  # rare: one small graph search per stalled formation
        nxt = _set_path(nxt, int(b), int(j), replan_one(world, int(b), int(j), centroid[b, j], g.replan_margin))
    if alone.any():
        nxt.stall[alone] = 0
        nxt.best_remaining[alone] = np.inf
    active = hold > 0
    if active.any():
        dist = np.linalg.norm(centroid[:, :, None] - centroid[:, None], axis=-1)
        dist[:, np.arange(m), np.arange(m)] = np.inf
        near = dist < world.d_group + g.group_influence + g.guard
        outranks = (remaining[:, :, None] < remaining[:, None, :]) | (
            (remaining[:, :, None] == remaining[:, None, :]) & (np.arange(m)[:, None] < np.arange(m)[None, :]))
        over = near & outranks.transpose(0, 2, 1)  # [b, i, j]: j outranks i and is near
        away = centroid[:, :, None] - centroid[:, None]
        away = (over[..., None] * away / np.maximum(dist, 1e-9)[..., None]).sum(2)
        to_goal = world.goals - centroid
        to_goal = to_goal / np.maximum(np.linalg.norm(to_goal, axis=-1, keepdims=True), 1e-9)
        right = np.stack([to_goal[..., 1], -to_goal[..., 0]], -1)
        d = away + right
        d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        vy = g.cruise_speed * d
        vy = group_guard(centroid, vy, world, g.group_margin, g.guard)
        vy = obstacle_guard(centroid, vy, world, inflated_radii(world, g.guard_margin), g.guard)
        velocity = np.where(active[..., None], vy, velocity)
        nxt.body_velocity = velocity
        nxt.best_remaining = np.where(active, np.inf, nxt.best_remaining)
    return velocity, nxt


@dataclass(frozen=True)
class VirtualStructureGuidance:
    """Virtual-structure formation guidance (see the module docstring).

    Parameters
    ----------
    gains : VirtualStructureGains
    """

    gains: VirtualStructureGains = VirtualStructureGains()
    name: str = "virtual"
    #: ``command`` returns a new state and never changes the one it is given (whose array fields
    #: all have the batch first): the clearance shield may roll the law out as its backup.
    pure_command: ClassVar[bool] = True

    def track_gain(self, world: World) -> float:
        """Slot-tracking gain in use, 1/s (the LQR design unless set in the gains)."""
        g = self.gains
        return g.track_gain if g.track_gain is not None else default_track_gain(float(world.dt), float(g.lookahead))

    def tracking_design(self, world: World) -> TrackingDesign:
        """The LQR design (A, B, K, closed-loop eigenvalues) behind the default gain for ``world``'s dt."""
        from formctl.guidance.design import DEFAULT_DESIGN, design_tracking_gains

        return design_tracking_gains(**{**DEFAULT_DESIGN, "dt": float(world.dt), "lookahead": self.gains.lookahead})

    def reset(self, world: World, poses: np.ndarray) -> VirtualStructureState:
        """Plan the centroid paths from the Kabsch frame of ``poses`` ``(B, N, 3)``."""
        poses = check_poses(poses, world)
        fit = kabsch_align(poses, world.formations)
        paths = plan_paths(world, fit.centroid, self.gains.plan_margin)
        seg = np.linalg.norm(np.diff(paths, axis=-2), axis=-1)
        arc = np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, -1)], -1)
        return VirtualStructureState(
            paths=paths, arclength=arc, progress=np.zeros(fit.angle.shape), orientation=fit.angle.copy(),
            body_velocity=np.zeros(fit.centroid.shape), best_remaining=np.full(fit.angle.shape, np.inf),
            stall=np.zeros(fit.angle.shape, dtype=np.int64), hold=np.zeros(fit.angle.shape, dtype=np.int64),
        )

    def body_command(
        self, fit: KabschFit, poses: np.ndarray, world: World, state: VirtualStructureState
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centroid velocity ``(B, M, 2)`` m/s, body rate ``(B, M)`` rad/s and updated progress ``(B, M)``."""
        return self._body(fit, poses, world, state)[:3]

    def _body(
        self, fit: KabschFit, poses: np.ndarray, world: World, state: VirtualStructureState
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`body_command` plus the remaining path length ``(B, M)`` m."""
        g = self.gains
        c = fit.centroid
        target, progress, remaining = follow_paths(c, state.paths, state.arclength, state.progress, g.carrot)
        lag = np.sqrt(((poses[..., :2] - fit.slots) ** 2).sum(-1))
        lag_max = (lag[:, :, None] * world.formations.onehot).max(1)
        speed = np.minimum(g.cruise_speed, g.goal_gain * remaining) / (1.0 + g.lag_slowdown * lag_max)
        to = target - c
        v = to / np.maximum(np.linalg.norm(to, axis=-1, keepdims=True), 1e-9) * speed[..., None]
        v = v + group_push(c, world, g)
        v = group_guard(c, v, world, g.group_margin, g.guard)
        v = obstacle_guard(c, v, world, inflated_radii(world, g.guard_margin), g.guard)
        sp = np.linalg.norm(v, axis=-1, keepdims=True)
        v = v * np.minimum(1.0, g.max_body_speed / np.maximum(sp, 1e-9))
        rate = np.clip(g.heading_gain * wrap_angle(state.orientation - fit.angle), -g.max_body_rate, g.max_body_rate)
        return v, rate, progress, remaining

    def command(
        self, poses: np.ndarray, world: World, state: VirtualStructureState
    ) -> tuple[np.ndarray, VirtualStructureState]:
        """Proposed controls ``(B, N, 2)`` (m/s, rad/s) and the next state."""
        poses = check_poses(poses, world)
        g = self.gains
        fit = kabsch_align(poses, world.formations)
        v, rate, progress, remaining = self._body(fit, poses, world, state)
        nxt = VirtualStructureState(state.paths, state.arclength, progress, state.orientation, v,
                                    state.best_remaining, state.stall, state.hold)
        if g.deadlock_window > 0:
            v, nxt = resolve_deadlocks(fit.centroid, v, remaining, world, g, nxt)
        u = track_slots(poses, fit.slots, slot_motion(fit, world, v, rate), self.track_gain(world), g.lookahead,
                        world.v_max, world.omega_max, g.align_speed)
        return u, nxt
