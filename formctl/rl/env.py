"""Environments over the formctl core: a batched training env, a Gymnasium env, a PettingZoo env.

All three share one step (`FormationVecEnv.step`): guidance ``u_g`` -> ``u = u_g + lambda *
scale(a)`` with the residual action ``a`` in [-1, 1] scaled to the input bounds in exactly one
place (`scale_action`) -> control terms -> safety filter -> clip -> plant (disturbance,
mismatch) -> projection -> reward of Eq. (8) (`formctl.metrics.step_reward`, weights
`formctl.metrics.RewardWeights`). An episode terminates when every formation centroid is
within the goal radius and is truncated at the horizon T.

* `FormationVecEnv`: B environments stepped together (the training form); environments are
  reset individually, so finished ones restart at once.
* `MultiFormationEnv`: a `gymnasium.Env` (registered as ``formctl/MultiFormation-v0``) whose
  observation is ``(N, 18)`` and action ``(N, 2)``.
* `MultiFormationParallelEnv`: a PettingZoo ``ParallelEnv``, one agent per robot, observation
  ``(18,)`` and action ``(2,)`` each; every agent receives the team reward.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from formctl.builder import PipelineSpec, build_pipeline, make_gate
from formctl.dynamics import GaussianDisturbance, check_finite
from formctl.errors import ConfigError, StateError
from formctl.generators import random_scenario
from formctl.metrics import RewardWeights, static_counts, step_metrics
from formctl.pipeline import Pipeline
from formctl.rl.actions import scale_action
from formctl.rl.mismatch import BatchMismatchPlant, Mismatch, MismatchPlant
from formctl.rl.observations import local_observations, observation_bounds
from formctl.scenario import ScenarioConfig
from formctl.world import build_world

__all__ = [
    "EnvConfig",
    "VecStep",
    "FormationVecEnv",
    "MultiFormationEnv",
    "MultiFormationParallelEnv",
    "scale_action",
    "make_pipeline",
    "ENV_ID",
]

ENV_ID = "formctl/MultiFormation-v0"


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines the environment dynamics (saved in training configs).

    Attributes
    ----------
    guidance : str
        Registered guidance law under the residual.
    filter, solver, projection, alpha, gate, gate_scale, lambda_min
        As in `formctl.builder.PipelineSpec`.
    noise : bool
        The paper's Gaussian disturbance.
    mismatch : dict
        Keyword arguments of `formctl.rl.mismatch.Mismatch` (empty: nominal actuators).
    residual_scale : float
        The residual is bounded by ``residual_scale * (v_max, omega_max)``; 1 is the paper's bound.
    reward : dict
        Keyword arguments of `formctl.metrics.RewardWeights` (empty: the defaults).
    horizon : int or None
        Steps T (default: the scenario's, 640).
    """

    guidance: str = "paper"
    filter: str = "none"
    solver: str | None = None
    projection: str = "state"
    alpha: float = 0.8
    gate: str = "min-rule"
    gate_scale: float = 2.5
    lambda_min: float = 0.2
    noise: bool = False
    mismatch: dict[str, float] = field(default_factory=dict)
    residual_scale: float = 1.0
    reward: dict[str, float] = field(default_factory=dict)
    horizon: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.residual_scale <= 1.0:
            raise ConfigError(f"env.residual_scale: must be in (0, 1], got {self.residual_scale}")
        unknown = set(self.reward) - set(RewardWeights.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"env.reward: unknown weight(s) {', '.join(sorted(unknown))}")
        Mismatch(**self.mismatch)  # validates the keys and values
        if self.gate == "no-regret":  # its monitor keeps per-episode state, which individual env resets would mix
            raise ConfigError("env.gate: 'no-regret' keeps per-episode state; train with min-rule, goal-fade, fade or "
                              "shield and add no-regret at evaluation")

    def spec(self) -> PipelineSpec:
        """The guidance/filter/projection part as a `PipelineSpec` (no corrector)."""
        return PipelineSpec(
            guidance=self.guidance, controller=None, filter=self.filter, solver=self.solver,
            projection=self.projection, alpha=self.alpha, noise=self.noise, gate=self.gate,
            gate_scale=self.gate_scale, lambda_min=self.lambda_min,
        )

    def weights(self) -> RewardWeights:
        """The reward weights."""
        return RewardWeights(**self.reward)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (JSON)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EnvConfig:
        """Inverse of `as_dict`; refuses unknown keys."""
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"env config: unknown key(s) {', '.join(sorted(unknown))}")
        return cls(**data)


def make_pipeline(cfg: EnvConfig) -> Pipeline:
    """The pipeline of ``cfg`` with the gate set and the plant replaced when there is mismatch."""
    pipe = build_pipeline(cfg.spec())
    pipe.gate = make_gate(cfg.gate, cfg.gate_scale, cfg.lambda_min, pipe.projection,
                          filtered=pipe.safety_filter is not None)
    mm = Mismatch(**cfg.mismatch)
    if not mm.nominal:
        pipe.plant = MismatchPlant(mm, GaussianDisturbance() if cfg.noise else None)
    return pipe


@dataclass
class VecStep:
    """The result of one `FormationVecEnv.step`.

    Attributes
    ----------
    obs : ndarray, shape (B, N, 18), float32
        Observations after the step (before any reset).
    reward : ndarray, shape (B,)
        Team reward of Eq. (8).
    terminated, truncated : ndarray of bool, shape (B,)
    episode : dict of ndarray
        Per-environment running episode figures: ``reward``, ``steps``, ``collisions``,
        ``formation_error`` (mean so far, m), ``success``.
    """

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: dict[str, np.ndarray]


class FormationVecEnv:
    """B environments stepped together, reset individually.

    Parameters
    ----------
    config : EnvConfig
    scenarios : sequence of ScenarioConfig
        The first scenarios (one per environment; they must share formations and obstacle count).
    seeds : sequence of int
        Disturbance/mismatch seed of each environment's first episode.
    goal_radius : float, optional
        Success radius (default: the scenarios'); change it with `set_goal_radius`.
    dynamics : ndarray, shape (B, 6), optional
        Per-environment actuator mismatch and disturbance switch (domain randomisation; columns
        `formctl.rl.mixture.DYNAMICS_FIELDS`), driven by `formctl.rl.mismatch.BatchMismatchPlant`;
        they replace ``config.mismatch`` and ``config.noise``. `reset` takes the rows of the
        restarted environments. Default: every environment has the configured dynamics.
    """

    def __init__(
        self, config: EnvConfig, scenarios: Sequence[ScenarioConfig], seeds: Sequence[int], goal_radius: float | None = None,
        dynamics: np.ndarray | None = None,
    ) -> None:
        if len(scenarios) != len(seeds) or not scenarios:
            raise ConfigError("FormationVecEnv: need one seed per scenario and at least one scenario")
        self.dynamics = None if dynamics is None else self._rows(dynamics, len(scenarios))
        self.config = config
        self.pipeline = make_pipeline(config)
        self.weights = config.weights()
        self.world = build_world(list(scenarios))
        if goal_radius is not None:
            self.world = self.world.with_goal_radius(goal_radius)
        self.horizon = int(config.horizon or self.world.horizon)
        b = self.world.batch
        self.rngs = [np.random.default_rng([1, int(s)]) for s in seeds]
        self.poses = self.world.start.copy()
        self.gstate = self.pipeline.reset(self.world, self.poses)
        self.k = np.zeros(b, dtype=np.int64)
        self.ep_reward = np.zeros(b)
        self.ep_collisions = static_counts(self.poses, self.world).collisions.astype(np.int64)
        self.ep_err = np.zeros(b)
        lo, hi = observation_bounds(self.world.workspace)
        self.obs_low, self.obs_high = lo, hi

    @property
    def num_envs(self) -> int:
        """B."""
        return self.world.batch

    @property
    def n_robots(self) -> int:
        """N."""
        return self.world.n_robots

    def set_goal_radius(self, goal_radius: float) -> None:
        """Change the success radius (the curriculum), metres."""
        self.world = self.world.with_goal_radius(goal_radius)

    def observe(self) -> np.ndarray:
        """Current observations ``(B, N, 18)`` float32."""
        return local_observations(self.poses, self.world)

    @staticmethod
    def _rows(dynamics: np.ndarray, n: int) -> np.ndarray:
        d = np.array(dynamics, dtype=float)
        if d.shape != (n, 6) or not np.isfinite(d).all():
            raise ConfigError(f"dynamics: expected finite rows of shape ({n}, 6), got {d.shape}")
        return d

    def reset(
        self, index: Sequence[int], scenarios: Sequence[ScenarioConfig], seeds: Sequence[int],
        dynamics: np.ndarray | None = None,
    ) -> np.ndarray:
        """Start new episodes in environments ``index`` and return all observations ``(B, N, 18)``.

        ``dynamics`` ``(len(index), 6)`` gives the new episodes' rows when the environment was
        built with per-environment dynamics (required then, refused otherwise).
        """
        index = [int(i) for i in index]
        if not index:
            return self.observe()
        if (dynamics is None) != (self.dynamics is None):
            raise ConfigError("reset: give dynamics rows exactly when the environment was built with dynamics")
        if dynamics is not None:
            self.dynamics[index] = self._rows(dynamics, len(index))
        new = build_world(list(scenarios))
        w = self.world
        if new.obstacles.shape[1:] != w.obstacles.shape[1:] or new.n_robots != w.n_robots:
            raise ConfigError("reset: new scenarios must match the batch's formations and obstacle count")
        goals, obstacles, start = w.goals.copy(), w.obstacles.copy(), w.start.copy()
        goals[index], obstacles[index], start[index] = new.goals, new.obstacles, new.start
        names = list(w.names) if w.names else [""] * w.batch
        for j, i in enumerate(index):
            names[i] = new.names[j]
            self.rngs[i] = np.random.default_rng([1, int(seeds[j])])
        self.world = replace(w, goals=goals, obstacles=obstacles, start=start, names=tuple(names))
        self.poses[index] = new.start
        self.k[index] = 0
        self.ep_reward[index] = 0.0
        self.ep_collisions[index] = static_counts(new.start, new).collisions
        self.ep_err[index] = 0.0
        if self.gstate is not None:  # stateful guidance: reset only the restarted environments
            sub = self.pipeline.guidance.reset(self.world.take(index), self.poses[index])
            self.gstate = merge_guidance_state(self.gstate, sub, index)
        return self.observe()

    def step(self, action: np.ndarray) -> VecStep:
        """Apply residual actions ``(B, N, 2)`` in [-1, 1] to every environment."""
        action = np.asarray(action, dtype=float)
        if action.shape != self.poses.shape[:2] + (2,):
            raise StateError(f"action: expected shape {self.poses.shape[:2] + (2,)}, got {action.shape}")
        check_finite(action, "action")
        world = self.world
        plant = None if self.dynamics is None else BatchMismatchPlant(self.dynamics)
        res = self.pipeline.step(
            self.poses, world, self.gstate, self.rngs, residual=scale_action(action, world, self.config.residual_scale),
            plant=plant,
        )
        nxt, self.gstate = res.poses, res.guidance_state
        sm = step_metrics(nxt, res.record.controls, world, self.weights)
        reward = sm.reward
        self.poses = nxt
        self.k += 1
        self.ep_reward += reward
        self.ep_collisions += sm.collisions
        self.ep_err += sm.rms.mean(-1)
        terminated = sm.at_goal.copy()
        truncated = (self.k >= self.horizon) & ~terminated
        episode = {
            "reward": self.ep_reward.copy(),
            "steps": self.k.copy(),
            "collisions": self.ep_collisions.copy(),
            "formation_error": self.ep_err / np.maximum(self.k, 1),
            "success": terminated.copy(),
        }
        return VecStep(self.observe(), reward, terminated, truncated, episode)

    # ----------------------------------------------------------------- resumable state
    def get_state(self) -> dict[str, Any]:
        """Everything that evolves (geometry, poses, counters, RNG states, guidance state) as arrays and plain types."""
        gstate = None
        if self.gstate is not None:
            if not is_dataclass(self.gstate):
                raise StateError("get_state: the guidance state must be a dataclass of arrays to be saved")
            gstate = {f.name: np.asarray(getattr(self.gstate, f.name)) for f in fields(self.gstate)}
        return {
            "guidance_state": gstate,
            "goals": self.world.goals.copy(), "obstacles": self.world.obstacles.copy(), "start": self.world.start.copy(),
            "names": list(self.world.names), "goal_radius": float(self.world.goal_radius), "poses": self.poses.copy(),
            "k": self.k.copy(), "ep_reward": self.ep_reward.copy(), "ep_collisions": self.ep_collisions.copy(),
            "ep_err": self.ep_err.copy(), "rngs": [g.bit_generator.state for g in self.rngs],
            **({} if self.dynamics is None else {"dynamics": self.dynamics.copy()}),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore `get_state` output (guidance state is rebuilt by the law's ``reset``)."""
        self.world = replace(
            self.world, goals=np.asarray(state["goals"], float), obstacles=np.asarray(state["obstacles"], float),
            start=np.asarray(state["start"], float), names=tuple(state["names"]), goal_radius=float(state["goal_radius"]),
        )
        self.poses = np.asarray(state["poses"], float).copy()
        self.k = np.asarray(state["k"], np.int64).copy()
        self.ep_reward = np.asarray(state["ep_reward"], float).copy()
        self.ep_collisions = np.asarray(state["ep_collisions"], np.int64).copy()
        self.ep_err = np.asarray(state["ep_err"], float).copy()
        for g, s in zip(self.rngs, state["rngs"]):
            g.bit_generator.state = s
        if (state.get("dynamics") is None) != (self.dynamics is None):
            raise StateError("set_state: the saved state and this environment differ in per-environment dynamics")
        if self.dynamics is not None:
            self.dynamics = self._rows(state["dynamics"], self.num_envs)
        self.gstate = self.pipeline.guidance.reset(self.world, self.poses)
        saved = state.get("guidance_state")
        if saved is not None and self.gstate is not None:
            self.gstate = replace(self.gstate, **{k: np.asarray(v) for k, v in saved.items()})


def merge_guidance_state(state: Any, sub: Any, index: Sequence[int]) -> Any:
    """Put the state ``sub`` of environments ``index`` into the batch state ``state``.

    States are dataclasses whose array fields carry the batch axis first (as every guidance
    law's state does); arrays that differ in a later axis (e.g. a padded waypoint list) are
    edge-padded to the larger size first, which repeats the last entry.
    """
    if state is None or sub is None:
        return state
    out = {}
    for f in fields(state):
        a, b = np.asarray(getattr(state, f.name)), np.asarray(getattr(sub, f.name))
        if a.ndim == 0:
            out[f.name] = getattr(state, f.name)
            continue
        shape = np.maximum(a.shape[1:], b.shape[1:])
        a = np.pad(a, [(0, 0)] + [(0, int(m - n)) for m, n in zip(shape, a.shape[1:])], mode="edge")
        b = np.pad(b, [(0, 0)] + [(0, int(m - n)) for m, n in zip(shape, b.shape[1:])], mode="edge")
        a = a.copy()
        a[list(index)] = b
        out[f.name] = a
    return replace(state, **out)


def _default_scenario(seed: int) -> ScenarioConfig:
    return random_scenario(seed)


class MultiFormationEnv(gym.Env):
    """Gymnasium environment: one scenario, all N robots at once.

    Observation ``Box((N, 18), float32)``, action ``Box(-1, 1, (N, 2), float32)`` (the residual,
    scaled to the input bounds by `scale_action`). ``reset(seed=s)`` draws the scenario and
    the disturbance stream from ``s``; ``options={"scenario": cfg}`` fixes the scenario.

    Parameters
    ----------
    config : EnvConfig, optional
    goal_radius : float, optional
        Success radius, metres (default 0.18).
    scenario_fn : callable, optional
        ``int -> ScenarioConfig`` (default `formctl.scenario.random_scenario`).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        config: EnvConfig | None = None,
        goal_radius: float | None = None,
        scenario_fn: Callable[[int], ScenarioConfig] | None = None,
    ) -> None:
        self.config = config or EnvConfig()
        self.goal_radius = goal_radius
        self.scenario_fn = scenario_fn or _default_scenario
        self._vec = FormationVecEnv(self.config, [self.scenario_fn(0)], [0], goal_radius)
        n = self._vec.n_robots
        lo, hi = self._vec.obs_low, self._vec.obs_high
        self.observation_space = spaces.Box(np.tile(lo, (n, 1)), np.tile(hi, (n, 1)), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (n, 2), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode; returns ``(obs (N, 18), info)``."""
        super().reset(seed=seed)
        s = int(self.np_random.integers(0, 2**31 - 1))
        cfg = (options or {}).get("scenario") or self.scenario_fn(s)
        obs = self._vec.reset([0], [cfg], [s])
        return obs[0], {"scenario": cfg.scenario.name}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply the residual action ``(N, 2)`` in [-1, 1]."""
        res = self._vec.step(np.asarray(action, dtype=float)[None])
        info = {k: v[0].item() for k, v in res.episode.items()}
        return res.obs[0], float(res.reward[0]), bool(res.terminated[0]), bool(res.truncated[0]), info


try:
    from pettingzoo import ParallelEnv as _ParallelEnv
except ModuleNotFoundError:  # pragma: no cover - pettingzoo is part of the rl extra
    _ParallelEnv = object  # type: ignore[misc,assignment]


class MultiFormationParallelEnv(_ParallelEnv):  # type: ignore[misc,valid-type]
    """PettingZoo ``ParallelEnv``: agent ``robot_i`` observes its ``(18,)`` vector and sets its ``(2,)`` residual.

    Every agent gets the team reward of Eq. (8) and all agents end together.

    Parameters
    ----------
    config, goal_radius, scenario_fn
        As in `MultiFormationEnv`.
    """

    metadata = {"name": "formctl_multiformation_v0", "render_modes": []}

    def __init__(
        self,
        config: EnvConfig | None = None,
        goal_radius: float | None = None,
        scenario_fn: Callable[[int], ScenarioConfig] | None = None,
    ) -> None:
        self._env = MultiFormationEnv(config, goal_radius, scenario_fn)
        n = self._env._vec.n_robots
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        self.agents: list[str] = []
        lo, hi = self._env._vec.obs_low, self._env._vec.obs_high
        self._obs_space = spaces.Box(lo, hi, dtype=np.float32)
        self._act_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.render_mode = None

    def observation_space(self, agent: str) -> spaces.Box:
        """``Box((18,), float32)``."""
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Box:
        """``Box(-1, 1, (2,), float32)``."""
        return self._act_space

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """Start an episode; returns per-agent observations and infos."""
        obs, _ = self._env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return {a: obs[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply every agent's action (a missing agent applies zero residual)."""
        a = np.zeros((len(self.possible_agents), 2))
        for i, name in enumerate(self.possible_agents):
            if name in actions:
                a[i] = actions[name]
        obs, r, term, trunc, _ = self._env.step(a)
        agents = self.agents
        out = (
            {n: obs[i] for i, n in enumerate(agents)},
            {n: r for n in agents},
            {n: term for n in agents},
            {n: trunc for n in agents},
            {n: {} for n in agents},
        )
        if term or trunc:
            self.agents = []
        return out


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="formctl.rl.env:MultiFormationEnv")

