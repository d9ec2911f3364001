"""Metrics (definitions: docs/formats.md) as pure, batched functions of poses and controls.

The simulator accumulates these step by step; `episode_metrics` recomputes the same
figures from a recorded episode, so saved `.npz` files and `metrics.json` always agree.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from formctl._kernels import count_pairs_below, obstacle_counts
from formctl.formations import FormationSet
from formctl.kabsch import centroids, formation_error

__all__ = [
    "RewardWeights",
    "pair_distances",
    "robot_pair_collisions",
    "obstacle_distances",
    "obstacle_contacts",
    "obstacle_margin_violations",
    "group_separation_violations",
    "goal_distances",
    "at_goal",
    "step_reward",
    "StepMetrics",
    "static_counts",
    "step_metrics",
    "episode_metrics",
    "summarize",
]


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward of Eq. (8) (the paper gives none; these are ours).

    r_k = -formation * sum_m e_m - goal * sum_m ||c_m - g_m|| - robot_collision * #{i<j: d_ij < d_min}
          - obstacle * #{(i, l): ||p_i - o_l|| < r_l + d_safe} - control * sum_i ||u_i||^2

    ``e_m`` is the mean squared Kabsch error of Eq. (4) (m^2), distances in m, controls in SI.
    """

    formation: float = 10.0
    goal: float = 0.1
    robot_collision: float = 1.0
    obstacle: float = 1.0
    control: float = 0.01

    def as_dict(self) -> dict[str, float]:
        """The weights as a plain dict (for result files)."""
        return asdict(self)


def pair_distances(positions: np.ndarray) -> np.ndarray:
    """Distances between robot centres, ``(B, N, N)`` metres, from ``positions`` ``(B, N, 2|3)``."""
    dx = positions[..., :, None, 0] - positions[..., None, :, 0]
    dy = positions[..., :, None, 1] - positions[..., None, :, 1]
    return np.sqrt(dx * dx + dy * dy)


def robot_pair_collisions(positions: np.ndarray, d_min: float) -> np.ndarray:
    """Number of robot pairs i < j of ``positions`` ``(..., N, 2|3)`` closer than ``d_min`` metres, ``(...)`` int."""
    lead = positions.shape[:-2]
    flat = positions.reshape(-1, *positions.shape[-2:])
    return count_pairs_below(flat[..., 0], flat[..., 1], d_min).reshape(lead)


def obstacle_distances(positions: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Centre distance of every robot of ``positions`` ``(B, N, 2|3)`` to every obstacle centre, ``(B, N, L)`` m.

    ``obstacles`` is ``(B, L, 3)`` ``[x, y, r]``.
    """
    dx = positions[..., :, None, 0] - obstacles[..., None, :, 0]
    dy = positions[..., :, None, 1] - obstacles[..., None, :, 1]
    return np.sqrt(dx * dx + dy * dy)


def obstacle_contacts(positions: np.ndarray, obstacles: np.ndarray, robot_radius: float) -> np.ndarray:
    """Pairs of ``positions`` ``(B, N, 2|3)`` and ``obstacles`` ``(B, L, 3)`` closer than ``r_l + robot_radius``, ``(B,)``."""
    d = obstacle_distances(positions, obstacles)
    return (d < obstacles[..., None, :, 2] + robot_radius).sum((-1, -2))


def obstacle_margin_violations(positions: np.ndarray, obstacles: np.ndarray, d_safe: float) -> np.ndarray:
    """Pairs of ``positions`` ``(B, N, 2|3)`` and ``obstacles`` ``(B, L, 3)`` closer than ``r_l + d_safe``, ``(B,)``."""
    d = obstacle_distances(positions, obstacles)
    return (d < obstacles[..., None, :, 2] + d_safe).sum((-1, -2))


def group_separation_violations(positions: np.ndarray, formations: FormationSet, d_group: float) -> np.ndarray:
    """Pairs of ``formations`` whose centroids in ``positions`` ``(B, N, 2|3)`` are closer than ``d_group`` m, ``(B,)``."""
    c = centroids(positions, formations)
    d = pair_distances(c)
    iu = np.triu_indices(formations.n_formations, 1)
    return (d[..., iu[0], iu[1]] < d_group).sum(-1)


def goal_distances(positions: np.ndarray, formations: FormationSet, goals: np.ndarray) -> np.ndarray:
    """Distance of every centroid of ``formations`` in ``positions`` ``(B, N, 2|3)`` to ``goals`` ``(B, M, 2)``, ``(B, M)`` m."""
    return np.linalg.norm(centroids(positions, formations) - goals, axis=-1)


def at_goal(positions: np.ndarray, formations: FormationSet, goals: np.ndarray, goal_radius: float) -> np.ndarray:
    """Whether every centroid of ``formations`` in ``positions`` is within ``goal_radius`` of ``goals``, ``(B,)`` bool."""
    return (goal_distances(positions, formations, goals) <= goal_radius).all(-1)


def step_reward(
    positions: np.ndarray,
    controls: np.ndarray,
    formations: FormationSet,
    goals: np.ndarray,
    obstacles: np.ndarray,
    d_min: float,
    d_safe: float,
    weights: RewardWeights,
    *,
    rms_error: np.ndarray | None = None,
    goal_dist: np.ndarray | None = None,
    robot_collisions: np.ndarray | None = None,
    margin_violations: np.ndarray | None = None,
) -> np.ndarray:
    """Reward of Eq. (8) for the transition that ended in ``positions`` under ``controls``.

    Parameters
    ----------
    positions : ndarray, shape (B, N, 2|3)
        Poses after the step (post-projection).
    controls : ndarray, shape (B, N, 2)
        Applied controls of the step.
    formations : FormationSet
    goals : ndarray, shape (B, M, 2)
    obstacles : ndarray, shape (B, L, 3)
    d_min, d_safe : float
        Metres.
    weights : RewardWeights
    rms_error, goal_dist, robot_collisions, margin_violations : ndarray, optional
        Precomputed terms (``(B, M)``, ``(B, M)``, ``(B,)``, ``(B,)``) to avoid recomputation.

    Returns
    -------
    ndarray, shape (B,)
    """
    e = formation_error(positions, formations) if rms_error is None else rms_error
    g = goal_distances(positions, formations, goals) if goal_dist is None else goal_dist
    rc = robot_pair_collisions(positions, d_min) if robot_collisions is None else robot_collisions
    ov = obstacle_margin_violations(positions, obstacles, d_safe) if margin_violations is None else margin_violations
    effort = (controls**2).sum((-1, -2))
    return -(
        weights.formation * (e**2).sum(-1)
        + weights.goal * g.sum(-1)
        + weights.robot_collision * rc
        + weights.obstacle * ov
        + weights.control * effort
    )


@dataclass(frozen=True)
class StepMetrics:
    """Every per-step figure of B environments after one transition (or at a start, without reward).

    Attributes
    ----------
    pair_collisions, contacts, margin, group : ndarray of int, shape (B,)
        Robot pairs closer than d_min; robot-obstacle pairs closer than ``r_l + robot_radius``
        (contact) and than ``r_l + d_safe`` (margin); formation pairs closer than d_group.
    rms : ndarray, shape (B, M) or None
        Formation error of every formation, m (None for `static_counts`).
    goal_dist : ndarray, shape (B, M) or None
        Centroid-to-goal distances, m.
    reward : ndarray, shape (B,) or None
        Eq. (8) reward of the transition.
    at_goal : ndarray of bool, shape (B,) or None
        Every centroid within the goal radius.
    """

    pair_collisions: np.ndarray
    contacts: np.ndarray
    margin: np.ndarray
    group: np.ndarray
    rms: np.ndarray | None = None
    goal_dist: np.ndarray | None = None
    reward: np.ndarray | None = None
    at_goal: np.ndarray | None = None

    @property
    def collisions(self) -> np.ndarray:
        """Physical contacts of the DESIGN definition: robot pairs plus robot-obstacle contacts, ``(B,)``."""
        return self.pair_collisions + self.contacts

    @property
    def violations(self) -> np.ndarray:
        """Safety violations: obstacle-margin pairs plus formation-separation pairs, ``(B,)``."""
        return self.margin + self.group


def static_counts(poses: np.ndarray, world: Any) -> StepMetrics:
    """Collision and violation counts of poses ``(B, N, 3)`` in ``world`` (no reward, no errors).

    The one place collisions and safety violations are counted; `step_metrics` adds the rest.

    Parameters
    ----------
    poses : ndarray, shape (B, N, 3)
        Poses (m, rad).
    world : World
        Supplies d_min, d_safe, d_group, the robot radius (m), obstacles and formations.
    """
    pc = robot_pair_collisions(poses, world.d_min)
    contacts, margin = obstacle_counts(poses[..., 0], poses[..., 1], world.obstacles, world.robot_radius, world.d_safe)
    group = group_separation_violations(poses, world.formations, world.d_group)
    return StepMetrics(pc, contacts, margin, group)


def step_metrics(poses: np.ndarray, controls: np.ndarray, world: Any, weights: RewardWeights) -> StepMetrics:
    """Every figure of the transition that ended in ``poses`` ``(B, N, 3)`` under ``controls`` ``(B, N, 2)``.

    The simulator and the training environments both accumulate episodes from this function.

    Parameters
    ----------
    poses : ndarray, shape (B, N, 3)
        Poses after the transition (post-projection), m and rad.
    controls : ndarray, shape (B, N, 2)
        Controls applied in the transition (m/s, rad/s).
    world : World
    weights : RewardWeights
        Weights of Eq. (8).
    """
    counts = static_counts(poses, world)
    fs = world.formations
    rms = formation_error(poses, fs)
    gd = goal_distances(poses, fs, world.goals)
    r = step_reward(
        poses, controls, fs, world.goals, world.obstacles, world.d_min, world.d_safe, weights,
        rms_error=rms, goal_dist=gd, robot_collisions=counts.pair_collisions, margin_violations=counts.margin,
    )
    return StepMetrics(counts.pair_collisions, counts.contacts, counts.margin, counts.group, rms, gd, r,
                       (gd <= world.goal_radius).all(-1))


def episode_metrics(
    poses: np.ndarray, controls: np.ndarray, world: Any, weights: RewardWeights | None = None
) -> dict[str, Any]:
    """Recompute every DESIGN.md metric of one recorded episode.

    Parameters
    ----------
    poses : ndarray, shape (K+1, N, 3)
        Recorded (post-projection) poses, k = 0..K.
    controls : ndarray, shape (K, N, 2)
        Applied controls.
    world : World
        A single-environment world (batch 1) with the episode's geometry.
    weights : RewardWeights, optional

    Returns
    -------
    dict
        ``success``, ``time_to_goal`` (s or None), ``steps`` (K), ``formation_error`` (m),
        ``collisions``, ``safety_violations``, ``reward``, ``control_effort``.
    """
    weights = weights or RewardWeights()
    fs = world.formations
    k_last = len(controls)
    obstacles = np.broadcast_to(world.obstacles[:1], (k_last + 1, *world.obstacles.shape[1:]))
    goals = np.broadcast_to(world.goals[:1], (k_last + 1, *world.goals.shape[1:]))
    rms = formation_error(poses, fs)
    reached = (goal_distances(poses, fs, goals) <= world.goal_radius).all(-1)
    hit = np.flatnonzero(reached[1:])
    success = bool(hit.size)
    collisions = robot_pair_collisions(poses, world.d_min) + obstacle_contacts(poses, obstacles, world.robot_radius)
    violations = obstacle_margin_violations(poses, obstacles, world.d_safe) + group_separation_violations(
        poses, fs, world.d_group
    )
    rewards = step_reward(
        poses[1:], controls, fs, goals[1:], obstacles[1:], world.d_min, world.d_safe, weights
    )
    return {
        "success": success,
        "time_to_goal": float((hit[0] + 1) * world.dt) if success else None,
        "steps": int(k_last),
        "formation_error": float(rms[1:].mean()) if k_last else float(rms.mean()),
        "collisions": int(collisions.sum()),
        "safety_violations": int(violations.sum()),
        "reward": float(rewards.sum()),
        "control_effort": float((controls**2).sum(-1).mean()) if k_last else 0.0,
    }


def summarize(episodes: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and std of every numeric figure over episodes (success as a rate, time to goal over successes)."""
    out: dict[str, dict[str, float]] = {}
    if not episodes:
        return out
    keys = [k for k, v in episodes[0].items() if isinstance(v, (bool, int, float, np.number)) or v is None]
    for k in keys:
        if k in ("seed",):
            continue
        vals = [float(e[k]) for e in episodes if e.get(k) is not None]
        if not vals:
            out[k] = {"mean": None, "std": None, "n": 0}  # type: ignore[dict-item]
            continue
        arr = np.asarray(vals)
        out[k] = {"mean": float(arr.mean()), "std": float(arr.std()), "n": len(vals)}
    return out
