"""The configuration of a training run (`TrainConfig`) and its schedules (goal radius, scenario seeds).

Settings added after the paper's setting (the scenario mixture, its phase-in, domain
randomisation and the evaluation sources) are written by `TrainConfig.as_dict` only when they
differ from their defaults, so a run of the paper's setting keeps the ``config.json`` and run
folder manifest it always had (and old run folders resume).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from formctl.errors import ConfigError
from formctl.rl.env import EnvConfig
from formctl.rl.mixture import check_source, normalize_scenarios, source_seed
from formctl.rl.td3 import AlgoConfig

__all__ = ["TrainConfig", "training_scenario_seed", "goal_radius_at", "NEW_DEFAULTS"]

#: Settings written to ``config.json`` only when they differ from these defaults.
NEW_DEFAULTS: dict[str, Any] = {
    "scenarios": (("random", 1.0),), "phase_in": True, "randomize_mismatch": 0.0, "randomize_noise": 0.0,
    "eval_scenarios": ("random",), "init_actor": None,
}


@dataclass(frozen=True)
class TrainConfig:
    """A training run.

    Attributes
    ----------
    algo : AlgoConfig
    env : EnvConfig
    episodes : int
        Finished training episodes (over all environments) before stopping.
    num_envs : int
        Environments stepped together, B (over all scenario sources).
    seed : int
    goal_radius_start, goal_radius_end : float
        Curriculum on the success radius, metres.
    curriculum_fraction : float
        Fraction of ``episodes`` over which the radius shrinks (and the sources are phased in).
    reward_scale : float
        Multiplies the reward stored for learning (logged rewards are unscaled).
    eval_every, eval_episodes, eval_seed : int
        Evaluate every ``eval_every`` finished episodes on seeds ``eval_seed + i`` of every
        source of ``eval_scenarios``.
    checkpoint_every : int
        Finished episodes between checkpoints.
    save_buffer : bool
        Put the replay buffer in the checkpoint (needed for an exact resume).
    max_minutes : float or None
        Stop (with a checkpoint) after this much training wall time; the run can be resumed.
    scenarios : tuple of (str, float)
        The training mixture: ``(source, weight)`` pairs (`formctl.rl.mixture`); also accepted
        as a ``--scenarios`` string (``"mixture"``, ``"random=0.4,family:ring"``), a sequence of
        sources, or a ``{source: weight}`` dict. Default: ``random`` only (the paper's setting).
    phase_in : bool
        Phase in every source after the first over the curriculum
        (`formctl.rl.mixture.phase_in_fraction`); no effect with one source.
    randomize_mismatch : float
        Half-width r in [0, 1) of the per-episode actuator mismatch draw (0: off;
        `formctl.rl.mixture.episode_dynamics`).
    randomize_noise : float
        Probability in [0, 1] that a training episode has the disturbance (0: off; needs
        ``env.noise`` off).
    eval_scenarios : tuple of str
        Sources of the periodic evaluation (``"train"``: the training sources); with several,
        ``best.pt`` is selected on the mean success (then reward) over them.
    init_actor : str or None
        A policy file (or a training ``checkpoint.pt``) whose actor starts the run, as the actor
        and its target, instead of a random initialisation (fine-tuning); the critics start
        fresh, so give ``algo.actor_warmup`` critic-only updates. Its hidden sizes and residual
        bound must be the run's. Used when the run starts, not on resume.
    """

    algo: AlgoConfig = field(default_factory=AlgoConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    episodes: int = 2000
    num_envs: int = 16
    seed: int = 0
    goal_radius_start: float = 0.50
    goal_radius_end: float = 0.18
    curriculum_fraction: float = 0.5
    reward_scale: float = 0.1
    eval_every: int = 200
    eval_episodes: int = 20
    eval_seed: int = 5000
    checkpoint_every: int = 200
    save_buffer: bool = True
    max_minutes: float | None = None
    scenarios: tuple[tuple[str, float], ...] = NEW_DEFAULTS["scenarios"]
    phase_in: bool = True
    randomize_mismatch: float = 0.0
    randomize_noise: float = 0.0
    eval_scenarios: tuple[str, ...] = NEW_DEFAULTS["eval_scenarios"]
    init_actor: str | None = None

    def __post_init__(self) -> None:
        for name in ("episodes", "num_envs", "eval_every", "eval_episodes", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"train.{name}: must be >= 1, got {getattr(self, name)}")
        if not 0 < self.goal_radius_end <= self.goal_radius_start:
            raise ConfigError("train: need 0 < goal_radius_end <= goal_radius_start")
        if not 0 <= self.curriculum_fraction <= 1:
            raise ConfigError(f"train.curriculum_fraction: must be in [0, 1], got {self.curriculum_fraction}")
        scenarios = normalize_scenarios(self.scenarios, "train.scenarios")
        object.__setattr__(self, "scenarios", scenarios)
        if self.num_envs < len(scenarios):
            raise ConfigError(f"train.num_envs (--batch): {self.num_envs} environments cannot hold the "
                              f"{len(scenarios)} scenario sources; need >= {len(scenarios)}")
        object.__setattr__(self, "eval_scenarios", self._eval_sources(self.eval_scenarios, scenarios))
        if not 0.0 <= float(self.randomize_mismatch) < 1.0:
            raise ConfigError(f"train.randomize_mismatch: must be in [0, 1), got {self.randomize_mismatch}")
        if not 0.0 <= float(self.randomize_noise) <= 1.0:
            raise ConfigError(f"train.randomize_noise: must be in [0, 1], got {self.randomize_noise}")
        if self.randomize_noise > 0 and self.env.noise:
            raise ConfigError("train.randomize_noise: the disturbance is already on in every episode (env.noise); "
                              "give one of --noise and --randomize-noise")
        object.__setattr__(self, "phase_in", bool(self.phase_in))
        if self.init_actor is not None:
            object.__setattr__(self, "init_actor", str(self.init_actor))

    @staticmethod
    def _eval_sources(value: Any, scenarios: tuple[tuple[str, float], ...]) -> tuple[str, ...]:
        items = [v.strip() for v in value.split(",")] if isinstance(value, str) else list(value)
        out: list[str] = []
        for item in items:
            if item == "train":
                out.extend(s for s, _ in scenarios)
            elif item == "mixture":
                out.extend(s for s, _ in normalize_scenarios("mixture"))
            else:
                out.append(check_source(item, "train.eval_scenarios"))
        if not out:
            raise ConfigError("train.eval_scenarios: give at least one source")
        return tuple(dict.fromkeys(out))

    @property
    def randomized(self) -> bool:
        """True when training episodes draw their own dynamics (mismatch or disturbance switch)."""
        return self.randomize_mismatch > 0 or self.randomize_noise > 0

    def as_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict (the settings of `NEW_DEFAULTS` only where they differ from it)."""
        d = asdict(self)
        d["algo"] = self.algo.as_dict()
        d["env"] = self.env.as_dict()
        d["scenarios"] = [list(p) for p in self.scenarios]
        d["eval_scenarios"] = list(self.eval_scenarios)
        for key, default in NEW_DEFAULTS.items():
            if getattr(self, key) == default:
                del d[key]
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of `as_dict`; refuses unknown keys."""
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"train config: unknown key(s) {', '.join(sorted(unknown))}")
        return cls(**{**data, "algo": AlgoConfig.from_dict(data["algo"]), "env": EnvConfig.from_dict(data["env"])})


def training_scenario_seed(seed: int, index: int, source: int = 0) -> int:
    """Scenario seed of the ``index``-th training episode of source ``source`` of run ``seed``.

    ``10**6 (seed + 1) + index + 10**9 source`` (`formctl.rl.mixture.source_seed`): disjoint
    from the evaluation (5000+) and test (10000+, 20000+) seeds.
    """
    return source_seed(seed, source, index)


def goal_radius_at(cfg: TrainConfig, episodes_done: int) -> float:
    """Curriculum radius after ``episodes_done`` finished episodes, metres."""
    span = cfg.curriculum_fraction * cfg.episodes
    frac = 1.0 if span <= 0 else min(1.0, episodes_done / span)
    return float(cfg.goal_radius_start + frac * (cfg.goal_radius_end - cfg.goal_radius_start))
