"""Batched closed-loop simulation of a `Pipeline` over a `World` of B environments.

Each environment runs until every formation centroid is within the goal radius
(terminated, success) or until the horizon T (truncated). A finished environment is frozen
(its poses stop changing and nothing more is counted), so one vectorised loop serves
environments that end at different steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formctl.dynamics import check_finite
from formctl.errors import StateError
from formctl.metrics import RewardWeights, static_counts, step_metrics
from formctl.pipeline import Pipeline
from formctl.world import World

__all__ = ["Rollout", "simulate", "make_rngs"]


def make_rngs(seeds: Sequence[int]) -> list[np.random.Generator]:
    """One independent generator per environment (episode seeds)."""
    return [np.random.default_rng(int(s)) for s in seeds]


@dataclass
class Rollout:
    """The result of `simulate` for B environments.

    Attributes
    ----------
    poses : ndarray, shape (B, T+1, N, 3) or None
        Recorded post-projection poses (entries after an episode's end repeat its last pose).
    controls : ndarray, shape (B, T, N, 2) or None
        Applied controls (after filter and clip; zero after the end).
    steps : ndarray of int, shape (B,)
        K, the last step of each episode.
    success : ndarray of bool, shape (B,)
    formation_error, collisions, safety_violations, reward, control_effort : ndarray, shape (B,)
        Per-episode metrics (DESIGN.md definitions).
    filter_fallbacks, filter_unsolved : ndarray of int, shape (B,)
        Steps where the safety filter used a fallback / could not solve the hard problem.
    filter_slack : ndarray, shape (B,)
        Total slack used by the filter over the episode.
    filter_time : list of float
        Wall time of each filter call (whole batch), seconds.
    stages : dict of ndarray
        With ``record_stages``: ``u_guide``, ``u_res``, ``lam``, ``u_proposed`` per step, ``(B, T, N, ...)``.
    wall_time : float
        Seconds for the whole rollout.
    """

    steps: np.ndarray
    success: np.ndarray
    formation_error: np.ndarray
    collisions: np.ndarray
    safety_violations: np.ndarray
    reward: np.ndarray
    control_effort: np.ndarray
    filter_fallbacks: np.ndarray
    filter_unsolved: np.ndarray
    filter_slack: np.ndarray
    dt: float
    poses: np.ndarray | None = None
    controls: np.ndarray | None = None
    filter_time: list[float] = field(default_factory=list)
    stages: dict[str, np.ndarray] = field(default_factory=dict)
    wall_time: float = 0.0

    @property
    def batch(self) -> int:
        """Number of environments."""
        return len(self.steps)

    def time_to_goal(self) -> np.ndarray:
        """``K * dt`` for successful episodes, NaN otherwise, ``(B,)`` seconds."""
        return np.where(self.success, self.steps * self.dt, np.nan)

    def episode(self, b: int) -> dict[str, Any]:
        """Metrics of environment ``b`` as a dict (the ``metrics.json`` entry, without file/seed)."""
        return {
            "success": bool(self.success[b]),
            "time_to_goal": float(self.steps[b] * self.dt) if self.success[b] else None,
            "steps": int(self.steps[b]),
            "formation_error": float(self.formation_error[b]),
            "collisions": int(self.collisions[b]),
            "safety_violations": int(self.safety_violations[b]),
            "reward": float(self.reward[b]),
            "control_effort": float(self.control_effort[b]),
            "filter_fallbacks": int(self.filter_fallbacks[b]),
            "filter_unsolved": int(self.filter_unsolved[b]),
            "filter_slack": float(self.filter_slack[b]),
        }


def simulate(
    world: World,
    pipeline: Pipeline,
    *,
    rng: np.random.Generator | Sequence[np.random.Generator] | None = None,
    horizon: int | None = None,
    record: bool = True,
    record_stages: bool = False,
    weights: RewardWeights | None = None,
    start: np.ndarray | None = None,
    progress: Callable[[int], None] | None = None,
    on_finish: Callable[[np.ndarray, Rollout], None] | None = None,
) -> Rollout:
    """Run ``pipeline`` in every environment of ``world``.

    Parameters
    ----------
    world : World
        B environments.
    pipeline : Pipeline
    rng : Generator or sequence of Generators, optional
        Source of the disturbance: one generator for the batch, or one per environment
        (then an episode's trajectory does not depend on the batch it runs in).
        Defaults to ``default_rng(0)``.
    horizon : int, optional
        Steps T (default: ``world.horizon``).
    record : bool
        Keep poses and controls (needed for episode files and plots).
    record_stages : bool
        Also keep guidance, residual, gate and proposal per step (for analysis).
    weights : RewardWeights, optional
    start : ndarray, shape (B, N, 3), optional
        Start poses (default: ``world.start``).
    progress : callable, optional
        Called with the step index after every step.
    on_finish : callable, optional
        Called as ``on_finish(envs, rollout)`` right after the step in which the environments
        ``envs`` (int array) reached their goals; ``rollout`` holds the state so far (the rows of
        ``envs`` are final). Truncated episodes are in the returned `Rollout` only. It lets a
        caller save finished episodes while the rest of the batch runs; it changes no number.

    Returns
    -------
    Rollout
    """
    t0 = time.perf_counter()
    weights = weights or RewardWeights()
    horizon = world.horizon if horizon is None else int(horizon)
    rng = np.random.default_rng(0) if rng is None else (rng if isinstance(rng, np.random.Generator) else list(rng))
    poses = np.array(world.start if start is None else start, dtype=float)
    check_finite(poses, "start pose")
    b, n = poses.shape[:2]

    active = np.ones(b, dtype=bool)
    steps = np.full(b, horizon, dtype=np.int64)
    success = np.zeros(b, dtype=bool)
    err_sum = np.zeros(b)
    reward = np.zeros(b)
    effort = np.zeros(b)
    sm0 = static_counts(poses, world)
    collisions = sm0.collisions.astype(np.int64)
    violations = sm0.violations.astype(np.int64)
    fallbacks = np.zeros(b, dtype=np.int64)
    unsolved = np.zeros(b, dtype=np.int64)
    slack = np.zeros(b)
    filter_time: list[float] = []

    rec_poses = np.empty((b, horizon + 1, n, 3)) if record else None
    rec_controls = np.zeros((b, horizon, n, 2)) if record else None
    if record:
        rec_poses[:, 0] = poses
    stages: dict[str, np.ndarray] = {}
    if record_stages:
        for key in ("u_guide", "u_res", "u_proposed"):
            stages[key] = np.zeros((b, horizon, n, 2))
        stages["lam"] = np.zeros((b, horizon, n))

    def _rollout(last: int) -> Rollout:
        cut = {}
        if record and last < horizon:
            cut = {"poses": rec_poses[:, : last + 1], "controls": rec_controls[:, :last]}
        return Rollout(
            steps=steps,
            success=success,
            formation_error=err_sum / np.maximum(steps, 1),
            collisions=collisions,
            safety_violations=violations,
            reward=reward,
            control_effort=effort / np.maximum(steps, 1),
            filter_fallbacks=fallbacks,
            filter_unsolved=unsolved,
            filter_slack=slack,
            dt=world.dt,
            poses=cut.get("poses", rec_poses),
            controls=cut.get("controls", rec_controls),
            filter_time=filter_time,
            stages={key: val[:, :last] for key, val in stages.items()} if record and last < horizon else stages,
            wall_time=time.perf_counter() - t0,
        )

    gstate = pipeline.reset(world, poses)
    last = 0
    for k in range(horizon):
        try:
            res = pipeline.step(poses, world, gstate, rng, weights=weights)
        except StateError as exc:
            raise StateError(f"step {k}: {exc}") from None
        nxt, gstate, rec = res.poses, res.guidance_state, res.record
        u = rec.controls
        if record_stages:
            stages["u_guide"][:, k] = rec.u_guide
            stages["u_proposed"][:, k] = rec.u_proposed
            if rec.u_res is not None:
                stages["u_res"][:, k] = rec.u_res
                stages["lam"][:, k] = rec.lam
        if rec.filter is not None:
            fr = rec.filter
            fallbacks += fr.fallback & active
            unsolved += ~fr.solved & active
            slack += np.where(active, fr.slack, 0.0)
            filter_time.append(fr.solve_time)
        if not active.all():
            nxt[~active] = poses[~active]
            u[~active] = 0.0

        # the fused path measured the step in its own pass; a frozen environment's figures are masked below
        sm = res.metrics if res.metrics is not None else step_metrics(nxt, u, world, weights)
        err_sum += np.where(active, sm.rms.mean(-1), 0.0)
        reward += np.where(active, sm.reward, 0.0)
        effort += np.where(active, (u**2).sum(-1).mean(-1), 0.0)
        collisions += np.where(active, sm.collisions, 0)
        violations += np.where(active, sm.violations, 0)
        if record:
            rec_poses[:, k + 1] = nxt
            rec_controls[:, k] = u

        done = active & sm.at_goal
        steps[done] = k + 1
        success |= done
        active &= ~done
        poses = nxt
        last = k + 1
        if on_finish is not None and done.any():
            on_finish(np.flatnonzero(done), _rollout(last))
        if progress is not None:
            progress(k)
        if not active.any():
            break

    return _rollout(last)
