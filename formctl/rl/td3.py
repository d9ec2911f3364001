"""TD3, with DDPG as a preset of the same update code.

The difference is four fields of `AlgoConfig` (see `AlgoConfig.ddpg`): one critic instead of
two, no target smoothing, actor delay 1 instead of 2, OU instead of Gaussian exploration.
The update rule is the single function `update`; networks and optimisers live in `Agent`,
the replay buffer in `ReplayBuffer`. Actions are in [-1, 1]; they are scaled to physical
units only by `formctl.rl.actions.scale_action`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from formctl.errors import ConfigError
from formctl.rl.observations import OBS_DIM, OBS_SCALE

__all__ = ["AlgoConfig", "Actor", "Critics", "Agent", "ReplayBuffer", "Batch", "update", "OUNoise", "GaussianNoise"]


@dataclass(frozen=True)
class AlgoConfig:
    """Hyperparameters (defaults: Table II of the paper, TD3 column).

    Attributes
    ----------
    algo : str
        ``td3`` or ``ddpg`` (a label; the fields below define the algorithm).
    actor_lr, critic_lr, gamma, tau, batch_size, buffer_size, warmup : float or int
        Table II (warm-up: transitions collected with uniform random actions before updates).
    n_critics : int
        2 (TD3, clipped double-Q) or 1 (DDPG).
    target_noise, target_noise_clip : float
        Target policy smoothing (0 disables it).
    policy_delay : int
        Actor and target update every ``policy_delay`` critic updates.
    exploration : str
        ``gaussian`` or ``ou``.
    exploration_sigma : float
        Std of the exploration noise, action units.
    ou_theta : float
        OU mean reversion per step.
    hidden : tuple of int
        Hidden layer widths of actor and critics.
    updates_per_step : int
        Gradient updates per batched environment step.
    actor_warmup : int
        Critic-only updates before the actor starts learning (a random critic would otherwise
        push the residual, and with it the closed loop, away from the guidance law).
    action_l2 : float
        Weight of ``mean(a^2)`` added to the actor loss (0: plain TD3/DDPG); keeps the residual
        small where the critic sees no benefit.
    """

    algo: str = "td3"
    actor_lr: float = 3e-4
    critic_lr: float = 8e-4
    gamma: float = 0.995
    tau: float = 0.005
    batch_size: int = 256
    buffer_size: int = 1_000_000
    warmup: int = 5_000
    n_critics: int = 2
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    policy_delay: int = 2
    exploration: str = "gaussian"
    exploration_sigma: float = 0.1
    ou_theta: float = 0.15
    hidden: tuple[int, ...] = (128, 128)
    updates_per_step: int = 1
    actor_warmup: int = 0
    action_l2: float = 0.0

    def __post_init__(self) -> None:
        if self.n_critics not in (1, 2):
            raise ConfigError(f"algo.n_critics: must be 1 or 2, got {self.n_critics}")
        if self.exploration not in ("gaussian", "ou"):
            raise ConfigError(f"algo.exploration: must be gaussian or ou, got {self.exploration!r}")
        if self.policy_delay < 1 or self.batch_size < 1 or self.buffer_size < self.batch_size:
            raise ConfigError("algo: need policy_delay >= 1, batch_size >= 1 and buffer_size >= batch_size")
        if not 0 < self.gamma < 1 or not 0 < self.tau <= 1:
            raise ConfigError(f"algo: need 0 < gamma < 1 and 0 < tau <= 1, got {self.gamma}, {self.tau}")
        for key, flag in (("actor_lr", "--actor-lr"), ("critic_lr", "algo.critic_lr")):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{flag}: must be a finite learning rate > 0, got {value}")

    @classmethod
    def td3(cls, **overrides: Any) -> AlgoConfig:
        """TD3: twin critics, target smoothing 0.2 clipped at 0.5, actor delay 2, Gaussian exploration."""
        return cls(**overrides)

    @classmethod
    def ddpg(cls, **overrides: Any) -> AlgoConfig:
        """DDPG: one critic, no smoothing, delay 1, OU exploration (sigma 0.2, theta 0.15)."""
        base = cls(algo="ddpg", n_critics=1, target_noise=0.0, policy_delay=1, exploration="ou", exploration_sigma=0.2)
        return replace(base, **overrides)

    @classmethod
    def preset(cls, algo: str, **overrides: Any) -> AlgoConfig:
        """``td3`` or ``ddpg``."""
        if algo not in ("td3", "ddpg"):
            raise ConfigError(f"--algo: unknown algorithm {algo!r}; choose td3 or ddpg")
        return getattr(cls, algo)(**overrides)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (JSON)."""
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AlgoConfig:
        """Inverse of `as_dict`; refuses unknown keys."""
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"algo config: unknown key(s) {', '.join(sorted(unknown))}")
        return cls(**{**data, "hidden": tuple(data.get("hidden", (128, 128)))})


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU(inplace=True))  # on the Linear's fresh output, which its backward does not need
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy ``o (..., 18) -> a (..., 2)`` in [-1, 1].

    The output layer starts at (nearly) zero so the untrained residual is (nearly) zero and
    the closed loop starts as the guidance law alone.
    """

    def __init__(self, obs_dim: int = OBS_DIM, act_dim: int = 2, hidden: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        self.kwargs = {"obs_dim": obs_dim, "act_dim": act_dim, "hidden": list(hidden)}
        self.register_buffer("obs_scale", torch.as_tensor(OBS_SCALE[:obs_dim]))
        self.net = _mlp([obs_dim, *hidden, act_dim])
        last = self.net[-1]
        nn.init.uniform_(last.weight, -1e-3, 1e-3)
        nn.init.zeros_(last.bias)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions in [-1, 1]."""
        return torch.tanh(self.net(obs * self.obs_scale))


class Critics(nn.Module):
    """``n`` independent Q networks ``(o, a) -> (n, ...)``."""

    def __init__(self, obs_dim: int = OBS_DIM, act_dim: int = 2, hidden: tuple[int, ...] = (128, 128), n: int = 2) -> None:
        super().__init__()
        self.register_buffer("obs_scale", torch.as_tensor(OBS_SCALE[:obs_dim]))
        self.qs = nn.ModuleList(_mlp([obs_dim + act_dim, *hidden, 1]) for _ in range(n))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Q values, shape ``(n, batch)``."""
        x = torch.cat([obs * self.obs_scale, act], dim=-1)
        return torch.stack([q(x).squeeze(-1) for q in self.qs])

    def first(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``Q_1(o, a)``, shape ``(batch,)`` (the critic the actor ascends)."""
        return self.qs[0](torch.cat([obs * self.obs_scale, act], dim=-1)).squeeze(-1)


def _adam_impl() -> dict[str, bool]:
    """The fastest Adam implementation this torch build has on CPU: fused (torch >= 2.4), else foreach."""
    probe = nn.Parameter(torch.zeros(1))
    try:
        torch.optim.Adam([probe], fused=True)
    except (RuntimeError, TypeError, ValueError):
        return {"fused": False, "foreach": True}
    return {"fused": True, "foreach": False}


_ADAM_IMPL = _adam_impl()


def _adam(params: Any, lr: float) -> torch.optim.Adam:
    """Adam with the fused (else foreach) multi-tensor kernel: one call updates every parameter."""
    return torch.optim.Adam(params, lr=lr, **_ADAM_IMPL)


def _load_adam_state(opt: torch.optim.Adam, state: dict[str, Any]) -> None:
    """Load an Adam state dict, keeping this build's implementation (fused or foreach).

    ``load_state_dict`` copies the saved ``fused``/``foreach`` flags into the parameter groups;
    checkpoints written before the fused optimiser say ``None`` there (the single-tensor loop),
    so the flags are set back, and the step counters made float32 tensors as the fused kernel
    requires. The moments are the same in every implementation, so old checkpoints resume.
    """
    opt.load_state_dict(state)
    for group in opt.param_groups:
        group.update(_ADAM_IMPL)
        for p in group["params"]:
            st = opt.state.get(p)
            if st and "step" in st:
                st["step"] = torch.as_tensor(st["step"], dtype=torch.float32, device=p.device).clone()


class Agent(nn.Module):
    """Networks, their targets and optimisers (everything `update` changes)."""

    def __init__(self, cfg: AlgoConfig, obs_dim: int = OBS_DIM, act_dim: int = 2) -> None:
        super().__init__()
        self.cfg = cfg
        self.actor = Actor(obs_dim, act_dim, cfg.hidden)
        self.critics = Critics(obs_dim, act_dim, cfg.hidden, cfg.n_critics)
        self.actor_target = Actor(obs_dim, act_dim, cfg.hidden)
        self.critics_target = Critics(obs_dim, act_dim, cfg.hidden, cfg.n_critics)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critics_target.load_state_dict(self.critics.state_dict())
        for p in (*self.actor_target.parameters(), *self.critics_target.parameters()):
            p.requires_grad_(False)
        self.actor_opt = _adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = _adam(self.critics.parameters(), cfg.critic_lr)
        self.n_updates = 0
        self._actor_params = list(self.actor.parameters())
        # Every target parameter and its source, in one list each: one `_foreach_lerp_` call.
        self._targets = [*self.actor_target.parameters(), *self.critics_target.parameters()]
        self._sources = [*self.actor.parameters(), *self.critics.parameters()]

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for observations ``(..., 18)`` -> ``(..., 2)`` float64."""
        return self.actor(torch.as_tensor(obs, dtype=torch.float32)).double().numpy()

    def training_state(self) -> dict[str, Any]:
        """Networks, targets, optimisers and the update counter (for checkpoints)."""
        return {
            "actor": self.actor.state_dict(), "critics": self.critics.state_dict(),
            "actor_target": self.actor_target.state_dict(), "critics_target": self.critics_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "n_updates": self.n_updates,
        }

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Inverse of `training_state`."""
        self.actor.load_state_dict(state["actor"])
        self.critics.load_state_dict(state["critics"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critics_target.load_state_dict(state["critics_target"])
        for opt, key in ((self.actor_opt, "actor_opt"), (self.critic_opt, "critic_opt")):
            _load_adam_state(opt, state[key])
        self.n_updates = int(state["n_updates"])


class Batch(NamedTuple):
    """A sampled minibatch (float32 tensors, first axis the batch)."""

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor
    next_obs: torch.Tensor
    done: torch.Tensor


class ReplayBuffer:
    """Preallocated ring buffer of transitions ``(o, a, r, o', terminated)``.

    Parameters
    ----------
    capacity : int
        Transitions (Table II: 1e6; about 150 MB at 18-value observations).
    obs_dim, act_dim : int
    """

    def __init__(self, capacity: int, obs_dim: int = OBS_DIM, act_dim: int = 2) -> None:
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((self.capacity, obs_dim), np.float32)
        self.act = np.zeros((self.capacity, act_dim), np.float32)
        self.rew = np.zeros(self.capacity, np.float32)
        self.done = np.zeros(self.capacity, np.float32)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, done: np.ndarray) -> None:
        """Append ``K`` transitions (first axis K), overwriting the oldest when full."""
        k = len(obs)
        idx = (self.pos + np.arange(k)) % self.capacity
        self.obs[idx], self.act[idx], self.rew[idx] = obs, act, rew
        self.next_obs[idx], self.done[idx] = next_obs, done
        self.pos = int((self.pos + k) % self.capacity)
        self.size = int(min(self.size + k, self.capacity))

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """A uniform minibatch drawn with ``rng``."""
        idx = rng.integers(0, self.size, batch_size)
        t = torch.from_numpy
        return Batch(t(self.obs[idx]), t(self.act[idx]), t(self.rew[idx]), t(self.next_obs[idx]), t(self.done[idx]))

    def state(self) -> dict[str, Any]:
        """The filled part as tensors (for exact resumption)."""
        n = self.size
        return {
            "obs": torch.from_numpy(self.obs[:n].copy()), "act": torch.from_numpy(self.act[:n].copy()),
            "rew": torch.from_numpy(self.rew[:n].copy()), "next_obs": torch.from_numpy(self.next_obs[:n].copy()),
            "done": torch.from_numpy(self.done[:n].copy()), "pos": self.pos, "size": self.size,
        }

    def load_state(self, state: dict[str, Any]) -> None:
        """Inverse of `state`."""
        n = int(state["size"])
        for key in ("obs", "act", "rew", "next_obs", "done"):
            getattr(self, key)[:n] = state[key].numpy()
        self.pos, self.size = int(state["pos"]), n


def update(agent: Agent, batch: Batch, generator: torch.Generator) -> tuple[float, float | None]:
    """One TD3/DDPG update: critics every call, actor and targets every ``policy_delay`` calls.

    ``y = r + gamma (1 - d) min_j Q'_j(o', clip(pi'(o') + clip(eps, -c, c), -1, 1))``,
    ``eps ~ N(0, target_noise^2)`` (zero for DDPG, and the min is over one critic). The critic
    loss is the sum over the critics of their mean squared TD errors; the actor ascends
    ``Q_1(o, pi(o))`` (minus ``action_l2 mean(a^2)``), its backward pass restricted to the actor's
    parameters (the critics' weight gradients are neither computed nor kept); the targets move by
    ``tau`` with one ``torch._foreach_lerp_`` over all of them (actor and critics together).

    Returns
    -------
    (float, float or None)
        Critic loss, and actor loss when the actor was updated.
    """
    cfg = agent.cfg
    with torch.no_grad():
        a2 = agent.actor_target(batch.next_obs)
        if cfg.target_noise > 0:
            eps = torch.randn(a2.shape, generator=generator).mul_(cfg.target_noise)
            a2 = a2.add_(eps.clamp_(-cfg.target_noise_clip, cfg.target_noise_clip)).clamp_(-1.0, 1.0)
        q2 = agent.critics_target(batch.next_obs, a2)
        q2 = q2[0] if len(q2) == 1 else torch.minimum(q2[0], q2[1])
        y = torch.addcmul(batch.rew, (1.0 - batch.done).mul_(cfg.gamma), q2)
    q = agent.critics(batch.obs, batch.act)
    critic_loss = F.mse_loss(q, y.expand_as(q), reduction="sum") / y.shape[0]
    agent.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward()
    agent.critic_opt.step()
    agent.n_updates += 1
    actor_loss = None
    if agent.n_updates % cfg.policy_delay == 0:
        if agent.n_updates > cfg.actor_warmup:
            a = agent.actor(batch.obs)
            loss = -agent.critics.first(batch.obs, a).mean()
            if cfg.action_l2 > 0:
                loss = loss + cfg.action_l2 * (a**2).mean()
            agent.actor_opt.zero_grad(set_to_none=True)
            loss.backward(inputs=agent._actor_params)
            agent.actor_opt.step()
            actor_loss = loss.item()
        with torch.no_grad():
            torch._foreach_lerp_(agent._targets, agent._sources, cfg.tau)
    return critic_loss.item(), actor_loss


class GaussianNoise:
    """I.i.d. Gaussian exploration noise, action units."""

    def __init__(self, shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> None:
        self.shape, self.sigma, self.rng = shape, sigma, rng

    def sample(self) -> np.ndarray:
        """Noise of ``shape``."""
        return self.rng.normal(0.0, self.sigma, self.shape)

    def reset(self, mask: np.ndarray) -> None:
        """Nothing to reset."""

    def state(self) -> dict[str, Any]:
        """No internal state beyond the shared generator."""
        return {}

    def load_state(self, state: dict[str, Any]) -> None:
        """Nothing to restore."""


class OUNoise:
    """Ornstein-Uhlenbeck exploration noise ``x += theta (0 - x) + sigma N(0, 1)``, one process per robot."""

    def __init__(self, shape: tuple[int, ...], sigma: float, theta: float, rng: np.random.Generator) -> None:
        self.shape, self.sigma, self.theta, self.rng = shape, sigma, theta, rng
        self.x = np.zeros(shape)

    def sample(self) -> np.ndarray:
        """Advance the processes one step and return them."""
        self.x = self.x - self.theta * self.x + self.sigma * self.rng.standard_normal(self.shape)
        return self.x.copy()

    def reset(self, mask: np.ndarray) -> None:
        """Restart the processes of environments ``mask`` (first axis) at zero."""
        self.x[mask] = 0.0

    def state(self) -> dict[str, Any]:
        """The process values."""
        return {"x": torch.from_numpy(self.x.copy())}

    def load_state(self, state: dict[str, Any]) -> None:
        """Inverse of `state`."""
        self.x = state["x"].numpy().copy()
