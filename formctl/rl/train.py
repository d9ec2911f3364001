"""Batched residual TD3/DDPG training with curriculum, periodic evaluation and exact resumption.

Centralised training, decentralised execution: B environments are stepped together and every
robot's transition ``(o_i, a_i, r, o_i', terminated)`` goes into one replay buffer that trains
one shared actor (each robot acts on its own 18-value observation); ``r`` is the team reward
of Eq. (8) times ``reward_scale``.

Curriculum: the success radius shrinks linearly from ``goal_radius_start`` (0.50 m) to
``goal_radius_end`` (0.18 m) over the first ``curriculum_fraction`` of the training episodes
(counted as finished episodes over all environments), then stays at 0.18 m; periodic
evaluation always uses 0.18 m on a fixed seeded set of scenarios (seeds ``eval_seed ...``)
that neither the training scenarios (seeds from ``10**6 * (seed + 1)``) nor the test seeds
(10000+) overlap.

Run folder: ``config.json``, ``log.jsonl`` (one line per finished training episode),
``eval.jsonl`` (one line per evaluation), ``learning_curve.png``, ``checkpoint.pt`` (latest,
atomic, everything needed to resume bit for bit: networks, targets, optimisers, buffer,
environment states, RNG states, counters) and ``best.pt`` (the policy with the best
evaluation success, then reward; a small policy file).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from formctl.errors import CheckpointError, ConfigError
from formctl.generators import random_scenario
from formctl.io import atomic_write, atomic_write_text
from formctl.rl.env import EnvConfig, FormationVecEnv, make_pipeline
from formctl.rl.observations import OBS_DIM
from formctl.rl.residual import CHECKPOINT_FORMAT, FORMAT_VERSION, ResidualPolicy, load_checkpoint_file, save_policy
from formctl.rl.td3 import Agent, AlgoConfig, GaussianNoise, OUNoise, ReplayBuffer, update
from formctl.simulator import simulate
from formctl.world import build_world

__all__ = ["TrainConfig", "train", "evaluate_policy", "training_scenario_seed", "plot_learning_curve", "goal_radius_at"]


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
        Environments stepped together, B.
    seed : int
    goal_radius_start, goal_radius_end : float
        Curriculum on the success radius, metres.
    curriculum_fraction : float
        Fraction of ``episodes`` over which the radius shrinks.
    reward_scale : float
        Multiplies the reward stored for learning (logged rewards are unscaled).
    eval_every, eval_episodes, eval_seed : int
        Evaluate every ``eval_every`` finished episodes on seeds ``eval_seed + i``.
    checkpoint_every : int
        Finished episodes between checkpoints.
    save_buffer : bool
        Put the replay buffer in the checkpoint (needed for an exact resume).
    max_minutes : float or None
        Stop (with a checkpoint) after this much training wall time; the run can be resumed.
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

    def __post_init__(self) -> None:
        for name in ("episodes", "num_envs", "eval_every", "eval_episodes", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"train.{name}: must be >= 1, got {getattr(self, name)}")
        if not 0 < self.goal_radius_end <= self.goal_radius_start:
            raise ConfigError("train: need 0 < goal_radius_end <= goal_radius_start")
        if not 0 <= self.curriculum_fraction <= 1:
            raise ConfigError(f"train.curriculum_fraction: must be in [0, 1], got {self.curriculum_fraction}")

    def as_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict."""
        d = asdict(self)
        d["algo"] = self.algo.as_dict()
        d["env"] = self.env.as_dict()
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of `as_dict`; refuses unknown keys."""
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"train config: unknown key(s) {', '.join(sorted(unknown))}")
        return cls(**{**data, "algo": AlgoConfig.from_dict(data["algo"]), "env": EnvConfig.from_dict(data["env"])})


def training_scenario_seed(seed: int, index: int) -> int:
    """Scenario seed of the ``index``-th training episode of run ``seed`` (disjoint from eval/test seeds)."""
    return 10**6 * (int(seed) + 1) + int(index)


def goal_radius_at(cfg: TrainConfig, episodes_done: int) -> float:
    """Curriculum radius after ``episodes_done`` finished episodes, metres."""
    span = cfg.curriculum_fraction * cfg.episodes
    frac = 1.0 if span <= 0 else min(1.0, episodes_done / span)
    return float(cfg.goal_radius_start + frac * (cfg.goal_radius_end - cfg.goal_radius_start))


def evaluate_policy(
    policy: ResidualPolicy | None, env_cfg: EnvConfig, seeds: list[int], goal_radius: float = 0.18
) -> dict[str, float]:
    """Deterministic evaluation on ``random_scenario(s)`` for ``s`` in ``seeds``.

    Returns
    -------
    dict
        ``success_rate``, ``mean_reward``, ``formation_error`` (m), ``collisions`` (per episode).
    """
    pipe = make_pipeline(env_cfg)
    pipe.corrector = policy
    if policy is None:
        pipe.gate = None
    world = build_world([random_scenario(s) for s in seeds]).with_goal_radius(goal_radius)
    rngs = [np.random.default_rng([1, int(s)]) for s in seeds]
    roll = simulate(world, pipe, rng=rngs, record=False, horizon=env_cfg.horizon, weights=env_cfg.weights())
    return {
        "success_rate": float(roll.success.mean()),
        "mean_reward": float(roll.reward.mean()),
        "formation_error": float(roll.formation_error.mean()),
        "collisions": float(roll.collisions.mean()),
    }


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _truncate_jsonl(path: Path, n: int) -> None:
    lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    atomic_write_text(path, "".join(lines[:n]))


def plot_learning_curve(run: Path, window: int = 50) -> Path:
    """Write ``learning_curve.png``: average reward and success rate (moving average) and the evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log, ev = _read_jsonl(run / "log.jsonl"), _read_jsonl(run / "eval.jsonl")
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    if log:
        ep = np.array([r["episode"] for r in log])
        w = max(1, min(window, len(log)))
        kern = np.ones(w) / w
        rew = np.convolve([r["reward"] for r in log], kern, mode="valid")
        suc = np.convolve([float(r["success"]) for r in log], kern, mode="valid")
        ax1.plot(ep[w - 1 :], rew, label=f"training (mean of {w})")
        ax2.plot(ep[w - 1 :], 100 * suc, label=f"training, curriculum r_g (mean of {w})")
    if ev:
        ax1.plot([r["episode"] for r in ev], [r["mean_reward"] for r in ev], "o-", label="evaluation")
        ax2.plot([r["episode"] for r in ev], [100 * r["success_rate"] for r in ev], "o-", label="evaluation, r_g = 0.18 m")
    ax1.set(xlabel="episode", ylabel="average episode reward", title="Average reward")
    ax2.set(xlabel="episode", ylabel="success %", title="Success rate", ylim=(-2, 102))
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = run / "learning_curve.png"
    with atomic_write(out) as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return out


def _np_state(state: Any) -> Any:
    if isinstance(state, dict):
        return {k: _np_state(v) for k, v in state.items()}
    return torch.from_numpy(np.ascontiguousarray(state)) if isinstance(state, np.ndarray) else state


def _from_tensors(state: Any) -> Any:
    if isinstance(state, dict):
        return {k: _from_tensors(v) for k, v in state.items()}
    return state.numpy() if isinstance(state, torch.Tensor) else state


class _Run:
    """The mutable state of one training run (what a checkpoint holds)."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.seed)  # network initialisation
        self.agent = Agent(cfg.algo)
        self.buffer = ReplayBuffer(cfg.algo.buffer_size)
        self.rng = np.random.default_rng([2, cfg.seed])
        self.torch_gen = torch.Generator().manual_seed(cfg.seed + 1)
        b = cfg.num_envs
        self.scenario_index = b
        seeds = [training_scenario_seed(cfg.seed, i) for i in range(b)]
        self.env = FormationVecEnv(cfg.env, [random_scenario(s) for s in seeds], seeds, goal_radius_at(cfg, 0))
        shape = (b, self.env.n_robots, 2)
        if cfg.algo.exploration == "ou":
            self.noise: GaussianNoise | OUNoise = OUNoise(shape, cfg.algo.exploration_sigma, cfg.algo.ou_theta, self.rng)
        else:
            self.noise = GaussianNoise(shape, cfg.algo.exploration_sigma, self.rng)
        self.env_steps = 0
        self.episodes_done = 0
        self.log_lines = 0
        self.eval_lines = 0
        self.next_eval = cfg.eval_every
        self.next_ckpt = cfg.checkpoint_every
        self.loss_acc = [0.0, 0, 0.0, 0]  # critic sum, count, actor sum, count since the last log line
        self.best = {"success_rate": -1.0, "mean_reward": -np.inf}
        self.wall = 0.0

    def state(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT, "version": FORMAT_VERSION, "config": self.cfg.as_dict(),
            "agent": self.agent.training_state(),
            "buffer": self.buffer.state() if self.cfg.save_buffer else None,
            "env": _np_state(self.env.get_state()), "noise": self.noise.state(),
            "rng": self.rng.bit_generator.state, "torch_rng": self.torch_gen.get_state(),
            "counters": {
                "env_steps": self.env_steps, "episodes_done": self.episodes_done, "scenario_index": self.scenario_index,
                "log_lines": self.log_lines, "eval_lines": self.eval_lines, "next_eval": self.next_eval,
                "next_ckpt": self.next_ckpt, "wall": self.wall,
            },
            "loss_acc": list(self.loss_acc), "best": dict(self.best),
        }

    def load(self, state: dict[str, Any]) -> None:
        self.agent.load_training_state(state["agent"])
        if state["buffer"] is not None:
            self.buffer.load_state(state["buffer"])
        self.env.set_state(_from_tensors(state["env"]))
        self.noise.load_state(state["noise"])
        self.rng.bit_generator.state = state["rng"]
        self.torch_gen.set_state(state["torch_rng"])
        c = state["counters"]
        self.env_steps, self.episodes_done, self.scenario_index = c["env_steps"], c["episodes_done"], c["scenario_index"]
        self.log_lines, self.eval_lines = c["log_lines"], c["eval_lines"]
        self.next_eval, self.next_ckpt, self.wall = c["next_eval"], c["next_ckpt"], float(c["wall"])
        self.loss_acc = list(state["loss_acc"])
        self.best = dict(state["best"])


def _policy(run: _Run) -> ResidualPolicy:
    return ResidualPolicy(run.agent.actor, run.cfg.env.residual_scale, f"residual-{run.cfg.algo.algo}")


def train(
    cfg: TrainConfig | None,
    out: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    on_checkpoint: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume) a residual policy in ``out``.

    Parameters
    ----------
    cfg : TrainConfig or None
        The run's configuration (``None`` with ``resume``: read from ``out/config.json``).
    out : path
        Run folder.
    resume : bool
        Continue from ``out/checkpoint.pt``; the log files are cut back to the checkpoint.
    progress : bool
        Show a tqdm bar.
    on_checkpoint : callable, optional
        Called with the finished-episode count after each checkpoint (tests use it to kill a run).

    Returns
    -------
    dict
        The last evaluation and the counters.
    """
    from tqdm import tqdm

    torch.set_num_threads(1)
    out = Path(out)
    ckpt_path = out / "checkpoint.pt"
    if resume:
        state = load_checkpoint_file(ckpt_path)
        if state["format"] != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{ckpt_path}: a policy file, not a training checkpoint; cannot resume from it")
        saved = TrainConfig.from_dict(state["config"])
        if cfg is not None and cfg.episodes != saved.episodes:
            # Extending a run keeps its curriculum: the radius schedule stays fixed in episodes.
            span = saved.curriculum_fraction * saved.episodes
            saved = TrainConfig.from_dict(
                {**state["config"], "episodes": cfg.episodes, "curriculum_fraction": min(1.0, span / cfg.episodes)}
            )
        cfg = saved
        run = _Run(cfg)
        run.load(state)
        _truncate_jsonl(out / "log.jsonl", run.log_lines)
        _truncate_jsonl(out / "eval.jsonl", run.eval_lines)
    else:
        if cfg is None:
            raise ConfigError("train: need a TrainConfig (or resume=True)")
        if ckpt_path.exists() or (out / "log.jsonl").exists():
            raise ConfigError(f"--out: {out} already holds a training run; use --resume {out} or another folder")
        out.mkdir(parents=True, exist_ok=True)
        run = _Run(cfg)
        for name in ("log.jsonl", "eval.jsonl"):
            (out / name).write_text("")
    atomic_write_text(out / "config.json", json.dumps(cfg.as_dict(), indent=2))

    env, agent, buf, acfg = run.env, run.agent, run.buffer, cfg.algo
    b, n = env.num_envs, env.n_robots
    obs = env.observe()
    log_fh = open(out / "log.jsonl", "a")  # noqa: SIM115 - kept open for the whole run
    bar = tqdm(total=cfg.episodes, initial=run.episodes_done, desc=f"train {acfg.algo}", unit="ep",
               disable=None if progress else True)
    t_start = time.perf_counter() - run.wall
    last_eval: dict[str, Any] = {}
    shown = 0.0  # the bar counts finished episodes; between them its line shows the steps, once a second

    def checkpoint() -> None:
        run.wall = time.perf_counter() - t_start
        log_fh.flush()
        with atomic_write(ckpt_path) as fh:
            torch.save(run.state(), fh)

    try:
        while run.episodes_done < cfg.episodes:
            if len(buf) < acfg.warmup:
                act = run.rng.uniform(-1.0, 1.0, (b, n, 2))
            else:
                act = np.clip(agent.act(obs) + run.noise.sample(), -1.0, 1.0)
            res = env.step(act)
            buf.add(
                obs.reshape(-1, OBS_DIM), act.reshape(-1, 2).astype(np.float32),
                np.repeat(res.reward * cfg.reward_scale, n).astype(np.float32),
                res.obs.reshape(-1, OBS_DIM), np.repeat(res.terminated, n).astype(np.float32),
            )
            run.env_steps += b
            if len(buf) >= max(acfg.warmup, acfg.batch_size):
                for _ in range(acfg.updates_per_step):
                    closs, aloss = update(agent, buf.sample(acfg.batch_size, run.rng), run.torch_gen)
                    run.loss_acc[0] += closs
                    run.loss_acc[1] += 1
                    if aloss is not None:
                        run.loss_acc[2] += aloss
                        run.loss_acc[3] += 1
            ended = np.flatnonzero(res.terminated | res.truncated)
            obs = res.obs
            if progress and time.perf_counter() - shown > 1.0:
                shown = time.perf_counter()
                bar.set_postfix_str(f"{run.env_steps} env steps", refresh=True)
            if ended.size:
                wall = time.perf_counter() - t_start
                closs = run.loss_acc[0] / run.loss_acc[1] if run.loss_acc[1] else None
                aloss = run.loss_acc[2] / run.loss_acc[3] if run.loss_acc[3] else None
                run.loss_acc = [0.0, 0, 0.0, 0]
                for i in ended:
                    run.episodes_done += 1
                    line = {
                        "episode": run.episodes_done, "env_steps": run.env_steps,
                        "reward": float(res.episode["reward"][i]), "success": bool(res.episode["success"][i]),
                        "goal_radius": float(env.world.goal_radius), "critic_loss": closs, "actor_loss": aloss,
                        "wall_time": round(wall, 3),
                    }
                    log_fh.write(json.dumps(line) + "\n")
                    run.log_lines += 1
                bar.update(len(ended))
                seeds = [training_scenario_seed(cfg.seed, run.scenario_index + j) for j in range(len(ended))]
                run.scenario_index += len(ended)
                obs = env.reset(ended, [random_scenario(s) for s in seeds], seeds)
                run.noise.reset(ended)
                env.set_goal_radius(goal_radius_at(cfg, run.episodes_done))
                if run.episodes_done >= run.next_eval or run.episodes_done >= cfg.episodes:
                    run.next_eval += cfg.eval_every
                    seeds_eval = [cfg.eval_seed + i for i in range(cfg.eval_episodes)]
                    last_eval = evaluate_policy(_policy(run), cfg.env, seeds_eval, cfg.goal_radius_end)
                    last_eval = {"episode": run.episodes_done, "env_steps": run.env_steps, **last_eval}
                    with open(out / "eval.jsonl", "a") as fh:
                        fh.write(json.dumps(last_eval) + "\n")
                    run.eval_lines += 1
                    key = (last_eval["success_rate"], last_eval["mean_reward"])
                    if key > (run.best["success_rate"], run.best["mean_reward"]):
                        run.best = {"success_rate": key[0], "mean_reward": key[1], "episode": run.episodes_done}
                        pol = _policy(run)
                        pol.meta = {"algo": acfg.algo, "guidance": cfg.env.guidance, "seed": cfg.seed,
                                    "episode": run.episodes_done, "env_steps": run.env_steps, "eval": last_eval}
                        save_policy(pol, out / "best.pt")
                    plot_learning_curve(out)
                    bar.set_postfix(eval_success=f"{last_eval['success_rate']:.2f}")
                timed_out = cfg.max_minutes is not None and time.perf_counter() - t_start > 60 * cfg.max_minutes
                if run.episodes_done >= run.next_ckpt or run.episodes_done >= cfg.episodes or timed_out:
                    run.next_ckpt += cfg.checkpoint_every
                    checkpoint()
                    if on_checkpoint is not None:
                        on_checkpoint(run.episodes_done)
                if timed_out:
                    break
    finally:
        log_fh.close()
        bar.close()
    plot_learning_curve(out)
    return {"last_eval": last_eval, "episodes": run.episodes_done, "env_steps": run.env_steps,
            "wall_time": time.perf_counter() - t_start, "best": run.best}
