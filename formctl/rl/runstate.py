"""The mutable state of a training run: agent, buffer, one batched environment per scenario source, RNGs.

Everything here goes into ``checkpoint.pt`` (`TrainingRun.state`) and comes back from it
(`TrainingRun.load`), so a resumed run continues bit for bit: networks, targets, optimisers,
replay buffer, every source's environment state (geometry, poses, counters, per-environment
RNG states, guidance state, per-episode dynamics), exploration noise, the numpy and torch RNG
states, the per-source episode counters and phase-in credits, and the run's counters.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from formctl.errors import ConfigError
from formctl.registry import CONTROLLERS, resolve
from formctl.rl.env import FormationVecEnv
from formctl.rl.mixture import episode_dynamics, source_scenario, source_seed, sub_batch_sizes
from formctl.rl.residual import CHECKPOINT_FORMAT, FORMAT_VERSION, ResidualPolicy, load_corrector
from formctl.rl.td3 import Agent, GaussianNoise, OUNoise, ReplayBuffer
from formctl.rl.trainconfig import TrainConfig, goal_radius_at
from formctl.scenario import ScenarioConfig

__all__ = ["SourceEnv", "TrainingRun", "MAX_DRAWS"]

#: Consecutive seeds a source may fail to generate (its generator's rejection sampling) before the run stops.
MAX_DRAWS = 20


def _np_state(state: Any) -> Any:
    if isinstance(state, dict):
        return {k: _np_state(v) for k, v in state.items()}
    return torch.from_numpy(np.ascontiguousarray(state)) if isinstance(state, np.ndarray) else state


def _from_tensors(state: Any) -> Any:
    if isinstance(state, dict):
        return {k: _from_tensors(v) for k, v in state.items()}
    return state.numpy() if isinstance(state, torch.Tensor) else state


@dataclass
class SourceEnv:
    """One scenario source of the mixture and its batched environment.

    Attributes
    ----------
    source : str
        ``random`` or ``family:NAME[:SIZE]``.
    index : int
        Position in the mixture (its seed range, `formctl.rl.mixture.source_seed`).
    env : FormationVecEnv
        Its sub-batch of environments.
    noise : GaussianNoise or OUNoise
        Exploration noise of shape ``(B_j, N_j, 2)``.
    next_k : int
        Episode counter: the next episode draws ``source_seed(seed, index, next_k)``.
    credit : float
        Phase-in accumulator: the source is stepped when it reaches 1.
    stats : list
        ``[successes, episodes]`` since the last evaluation.
    """

    source: str
    index: int
    env: FormationVecEnv
    noise: GaussianNoise | OUNoise
    next_k: int = 0
    credit: float = 0.0
    stats: list[int] = field(default_factory=lambda: [0, 0])


class TrainingRun:
    """The mutable state of one training run (what a checkpoint holds).

    Parameters
    ----------
    cfg : TrainConfig
    """

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.seed)  # network initialisation
        self.agent = Agent(cfg.algo)
        if cfg.init_actor is not None:
            self._init_actor(cfg.init_actor)
        self.buffer = ReplayBuffer(cfg.algo.buffer_size)
        self.rng = np.random.default_rng([2, cfg.seed])
        self.torch_gen = torch.Generator().manual_seed(cfg.seed + 1)
        sizes = sub_batch_sizes([w for _, w in cfg.scenarios], cfg.num_envs)
        self.sources: list[SourceEnv] = []
        for j, ((source, _), b) in enumerate(zip(cfg.scenarios, sizes)):
            src = SourceEnv(source, j, None, None)  # type: ignore[arg-type] - filled below
            drawn = [self.draw(src) for _ in range(b)]
            env = FormationVecEnv(cfg.env, [c for c, _, _ in drawn], [s for _, s, _ in drawn], goal_radius_at(cfg, 0),
                                  dynamics=np.stack([d for _, _, d in drawn]) if cfg.randomized else None)
            shape = (b, env.n_robots, 2)
            if cfg.algo.exploration == "ou":
                src.noise = OUNoise(shape, cfg.algo.exploration_sigma, cfg.algo.ou_theta, self.rng)
            else:
                src.noise = GaussianNoise(shape, cfg.algo.exploration_sigma, self.rng)
            src.env = env
            self.sources.append(src)
        self.env_steps = 0
        self.episodes_done = 0
        self.log_lines = 0
        self.eval_lines = 0
        self.next_eval = cfg.eval_every
        self.next_ckpt = cfg.checkpoint_every
        self.loss_acc = [0.0, 0, 0.0, 0]  # critic sum, count, actor sum, count since the last log line
        self.best = {"success_rate": -1.0, "mean_reward": -np.inf}
        self.wall = 0.0

    def _init_actor(self, path: str) -> None:
        """Start the actor and its target from the actor of the policy file ``path`` (or a registered name)."""
        policy = resolve("controller", path) if path in CONTROLLERS else load_corrector(path)
        if not isinstance(policy, ResidualPolicy):
            raise ConfigError(f"--init-from: {path!r} is not a trained policy (no actor to start from)")
        hidden = tuple(int(w) for w in policy.actor.kwargs["hidden"])
        if hidden != tuple(self.cfg.algo.hidden):
            raise ConfigError(f"--init-from: {path} has hidden layers {','.join(map(str, hidden))}, the run "
                              f"{','.join(map(str, self.cfg.algo.hidden))}; give --hidden {','.join(map(str, hidden))}")
        if policy.residual_scale != self.cfg.env.residual_scale:
            raise ConfigError(f"--init-from: {path} bounds its residual at {policy.residual_scale}, the run at "
                              f"{self.cfg.env.residual_scale}; give --residual-scale {policy.residual_scale}")
        state = policy.actor.state_dict()
        self.agent.actor.load_state_dict(state)
        self.agent.actor_target.load_state_dict(state)

    @property
    def env(self) -> FormationVecEnv:
        """The first source's environment (the only one in the paper's setting)."""
        return self.sources[0].env

    def draw(self, src: SourceEnv) -> tuple[ScenarioConfig, int, np.ndarray | None]:
        """The next episode of ``src``: its scenario, seed and dynamics row (None unless randomised).

        A seed the source's generator cannot realise is skipped (at most `MAX_DRAWS` in a row).
        """
        cfg = self.cfg
        for _ in range(MAX_DRAWS):
            seed = source_seed(cfg.seed, src.index, src.next_k)
            src.next_k += 1
            try:
                scenario = source_scenario(src.source, seed)
            except ConfigError:
                continue
            dyn = episode_dynamics(cfg.env.mismatch, cfg.env.noise, cfg.randomize_mismatch, cfg.randomize_noise,
                                   seed) if cfg.randomized else None
            return scenario, seed, dyn
        raise ConfigError(f"train: source {src.source!r} failed to generate {MAX_DRAWS} scenarios in a row")

    def reset(self, src: SourceEnv, ended: np.ndarray) -> np.ndarray:
        """Start the next episodes of ``src`` in its environments ``ended``; returns its observations."""
        drawn = [self.draw(src) for _ in range(len(ended))]
        obs = src.env.reset(ended, [c for c, _, _ in drawn], [s for _, s, _ in drawn],
                            np.stack([d for _, _, d in drawn]) if self.cfg.randomized else None)
        src.noise.reset(ended)
        return obs

    def state(self) -> dict[str, Any]:
        """Everything needed to resume, as tensors and plain types (``torch.load(weights_only=True)``)."""
        first = self.sources[0]
        return {
            "format": CHECKPOINT_FORMAT, "version": FORMAT_VERSION, "config": self.cfg.as_dict(),
            "agent": self.agent.training_state(),
            "buffer": self.buffer.state() if self.cfg.save_buffer else None,
            "envs": [_np_state(s.env.get_state()) for s in self.sources],
            "noises": [s.noise.state() for s in self.sources],
            "rng": self.rng.bit_generator.state, "torch_rng": self.torch_gen.get_state(),
            "counters": {
                "env_steps": self.env_steps, "episodes_done": self.episodes_done, "scenario_index": first.next_k,
                "log_lines": self.log_lines, "eval_lines": self.eval_lines, "next_eval": self.next_eval,
                "next_ckpt": self.next_ckpt, "wall": self.wall,
                "sources": [{"next_k": s.next_k, "credit": s.credit, "stats": list(s.stats)} for s in self.sources],
            },
            "loss_acc": list(self.loss_acc), "best": dict(self.best),
        }

    def load(self, state: dict[str, Any]) -> None:
        """Restore `state` output (also the single-environment checkpoints written before mixtures)."""
        self.agent.load_training_state(state["agent"])
        if state["buffer"] is not None:
            self.buffer.load_state(state["buffer"])
        envs = state["envs"] if "envs" in state else [state["env"]]
        noises = state["noises"] if "noises" in state else [state["noise"]]
        c = state["counters"]
        per_source = c.get("sources", [{"next_k": c["scenario_index"], "credit": 0.0, "stats": [0, 0]}])
        if not len(envs) == len(noises) == len(per_source) == len(self.sources):
            raise ConfigError(f"checkpoint: {len(envs)} environment states for {len(self.sources)} scenario sources")
        for src, env_state, noise_state, counters in zip(self.sources, envs, noises, per_source):
            src.env.set_state(_from_tensors(env_state))
            src.noise.load_state(noise_state)
            src.next_k, src.credit, src.stats = int(counters["next_k"]), float(counters["credit"]), list(counters["stats"])
        self.rng.bit_generator.state = state["rng"]
        self.torch_gen.set_state(state["torch_rng"])
        self.env_steps, self.episodes_done = c["env_steps"], c["episodes_done"]
        self.log_lines, self.eval_lines = c["log_lines"], c["eval_lines"]
        self.next_eval, self.next_ckpt, self.wall = c["next_eval"], c["next_ckpt"], float(c["wall"])
        self.loss_acc = list(state["loss_acc"])
        self.best = dict(state["best"])
