"""Batched residual TD3/DDPG training with curriculum, scenario mixtures, periodic evaluation and exact resumption.

Centralised training, decentralised execution: B environments are stepped together and every
robot's transition ``(o_i, a_i, r, o_i', terminated)`` goes into one replay buffer that trains
one shared actor (each robot acts on its own 18-value observation); ``r`` is the team reward
of Eq. (8) times ``reward_scale``.

Scenarios: by default every episode draws ``random_scenario`` (the paper's setting). A mixture
(``TrainConfig.scenarios``, `formctl.rl.mixture`) runs one batched environment per source, with
a share of the B environments from its weight; every iteration steps them all (phased-in
sources on a growing fraction of iterations) and pools their transitions in the one buffer.

Curriculum: the success radius shrinks linearly from ``goal_radius_start`` (0.50 m) to
``goal_radius_end`` (0.18 m) over the first ``curriculum_fraction`` of the training episodes
(counted as finished episodes over all environments), then stays at 0.18 m; periodic
evaluation always uses 0.18 m on a fixed seeded set of scenarios (seeds ``eval_seed ...``, of
every source of ``eval_scenarios``; default random only) that neither the training scenarios
(seeds from ``10**6 * (seed + 1)``) nor the test seeds (10000+, 20000+) overlap.

Run folder: ``config.json``, ``log.jsonl`` (one line per finished training episode),
``eval.jsonl`` (one line per evaluation), ``learning_curve.png``, ``checkpoint.pt`` (latest,
atomic, everything needed to resume bit for bit: networks, targets, optimisers, buffer,
environment states, RNG states, counters; `formctl.rl.runstate`) and ``best.pt`` (the policy
with the best evaluation success, then reward; a small policy file).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from formctl.errors import CheckpointError, ConfigError
from formctl.io import atomic_write, atomic_write_text
from formctl.rl.curves import plot_learning_curve, truncate_jsonl
from formctl.rl.env import EnvConfig, make_pipeline
from formctl.rl.mixture import phase_in_fraction, source_scenario
from formctl.rl.observations import OBS_DIM
from formctl.rl.residual import CHECKPOINT_FORMAT, ResidualPolicy, load_checkpoint_file, save_policy
from formctl.rl.runstate import SourceEnv, TrainingRun
from formctl.rl.td3 import update
from formctl.rl.trainconfig import TrainConfig, goal_radius_at, training_scenario_seed
from formctl.simulator import simulate
from formctl.world import build_world

__all__ = ["TrainConfig", "train", "evaluate_policy", "evaluate_sources", "training_scenario_seed",
           "plot_learning_curve", "goal_radius_at"]

METRICS = ("success_rate", "mean_reward", "formation_error", "collisions")


def evaluate_policy(
    policy: ResidualPolicy | None, env_cfg: EnvConfig, seeds: list[int], goal_radius: float = 0.18,
    scenario: str = "random",
) -> dict[str, float]:
    """Deterministic evaluation on the scenarios of ``scenario`` for the seeds ``seeds``.

    Parameters
    ----------
    policy : ResidualPolicy or None
        None evaluates the guidance law alone (no gate).
    env_cfg : EnvConfig
    seeds : list of int
        Scenario (and disturbance) seed of every episode.
    goal_radius : float
        Success radius, metres.
    scenario : str
        ``random`` (``random_scenario(s)``) or ``family:NAME[:SIZE]``.

    Returns
    -------
    dict
        ``success_rate``, ``mean_reward``, ``formation_error`` (m), ``collisions`` (per episode).
    """
    pipe = make_pipeline(env_cfg)
    pipe.corrector = policy
    if policy is None:
        pipe.gate = None
    world = build_world([source_scenario(scenario, s) for s in seeds]).with_goal_radius(goal_radius)
    rngs = [np.random.default_rng([1, int(s)]) for s in seeds]
    roll = simulate(world, pipe, rng=rngs, record=False, horizon=env_cfg.horizon, weights=env_cfg.weights())
    return {
        "success_rate": float(roll.success.mean()),
        "mean_reward": float(roll.reward.mean()),
        "formation_error": float(roll.formation_error.mean()),
        "collisions": float(roll.collisions.mean()),
    }


def evaluate_sources(
    policy: ResidualPolicy | None, env_cfg: EnvConfig, sources: Sequence[str], seeds: list[int],
    goal_radius: float = 0.18,
) -> dict[str, Any]:
    """`evaluate_policy` on every source; one source gives its figures, several their means plus ``sources``.

    Parameters
    ----------
    policy, env_cfg, seeds, goal_radius
        As in `evaluate_policy` (every source uses the same seeds, its own generator).
    sources : sequence of str
        Scenario sources.

    Returns
    -------
    dict
        The four figures of `evaluate_policy` (means over the sources) and, for several
        sources, ``sources``: ``{source: figures}``.
    """
    per = {src: evaluate_policy(policy, env_cfg, seeds, goal_radius, src) for src in sources}
    if len(per) == 1:
        return next(iter(per.values()))
    return {**{k: float(np.mean([p[k] for p in per.values()])) for k in METRICS}, "sources": per}


def _policy(run: TrainingRun) -> ResidualPolicy:
    return ResidualPolicy(run.agent.actor, run.cfg.env.residual_scale, f"residual-{run.cfg.algo.algo}")


def _act(run: TrainingRun, stepped: list[SourceEnv], obs: dict[int, np.ndarray]) -> list[np.ndarray]:
    """Actions of the stepped sources: uniform during warm-up, else the actor plus exploration noise."""
    acfg = run.cfg.algo
    if len(run.buffer) < acfg.warmup:
        return [run.rng.uniform(-1.0, 1.0, (s.env.num_envs, s.env.n_robots, 2)) for s in stepped]
    if len(stepped) == 1:  # the single-source path, exactly as before mixtures
        mean = [run.agent.act(obs[stepped[0].index])]
    else:  # one forward pass for every source
        flat = run.agent.act(np.concatenate([obs[s.index].reshape(-1, OBS_DIM) for s in stepped]))
        cuts = np.cumsum([s.env.num_envs * s.env.n_robots for s in stepped])[:-1]
        mean = [a.reshape(s.env.num_envs, s.env.n_robots, 2) for a, s in zip(np.split(flat, cuts), stepped)]
    return [np.clip(m + s.noise.sample(), -1.0, 1.0) for m, s in zip(mean, stepped)]


def _stepped(run: TrainingRun) -> list[SourceEnv]:
    """The sources stepped this iteration: the first always, the others by their phase-in credit."""
    cfg = run.cfg
    p = phase_in_fraction(run.episodes_done, cfg.curriculum_fraction * cfg.episodes) if cfg.phase_in else 1.0
    out = [run.sources[0]]
    for src in run.sources[1:]:
        if p >= 1.0:
            out.append(src)
            continue
        src.credit += p
        if src.credit >= 1.0:
            src.credit -= 1.0
            out.append(src)
    return out


def _open(cfg: TrainConfig | None, out: Path, resume: bool) -> tuple[TrainConfig, TrainingRun]:
    """The run to continue (``resume``) or to start in ``out``."""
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
        run = TrainingRun(saved)
        run.load(state)
        truncate_jsonl(out / "log.jsonl", run.log_lines)
        truncate_jsonl(out / "eval.jsonl", run.eval_lines)
        return saved, run
    if cfg is None:
        raise ConfigError("train: need a TrainConfig (or resume=True)")
    if ckpt_path.exists() or (out / "log.jsonl").exists():
        raise ConfigError(f"--out: {out} already holds a training run; use --resume {out} or another folder")
    out.mkdir(parents=True, exist_ok=True)
    run = TrainingRun(cfg)
    for name in ("log.jsonl", "eval.jsonl"):
        (out / name).write_text("")
    return cfg, run


def _evaluate(run: TrainingRun, out: Path) -> dict[str, Any]:
    """One periodic evaluation: append it to ``eval.jsonl``, keep ``best.pt``, redraw the curve."""
    cfg = run.cfg
    seeds = [cfg.eval_seed + i for i in range(cfg.eval_episodes)]
    ev = evaluate_sources(_policy(run), cfg.env, cfg.eval_scenarios, seeds, cfg.goal_radius_end)
    ev = {"episode": run.episodes_done, "env_steps": run.env_steps, **ev}
    if len(run.sources) > 1:  # training success of every source since the previous evaluation
        ev["train_success"] = {s.source: (s.stats[0] / s.stats[1] if s.stats[1] else None) for s in run.sources}
        ev["train_episodes"] = {s.source: s.stats[1] for s in run.sources}
        for s in run.sources:
            s.stats = [0, 0]
    with open(out / "eval.jsonl", "a") as fh:
        fh.write(json.dumps(ev) + "\n")
    run.eval_lines += 1
    key = (ev["success_rate"], ev["mean_reward"])
    if key > (run.best["success_rate"], run.best["mean_reward"]):
        run.best = {"success_rate": key[0], "mean_reward": key[1], "episode": run.episodes_done}
        pol = _policy(run)
        pol.meta = {"algo": cfg.algo.algo, "guidance": cfg.env.guidance, "seed": cfg.seed,
                    "episode": run.episodes_done, "env_steps": run.env_steps, "eval": ev}
        save_policy(pol, out / "best.pt")
    plot_learning_curve(out)
    return ev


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
    cfg, run = _open(cfg, out, resume)
    atomic_write_text(out / "config.json", json.dumps(cfg.as_dict(), indent=2))

    agent, buf, acfg = run.agent, run.buffer, cfg.algo
    mixture = len(run.sources) > 1
    obs = {s.index: s.env.observe() for s in run.sources}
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
            stepped = _stepped(run)
            results = []
            for src, act in zip(stepped, _act(run, stepped, obs)):
                env, n = src.env, src.env.n_robots
                res = env.step(act)
                buf.add(
                    obs[src.index].reshape(-1, OBS_DIM), act.reshape(-1, 2).astype(np.float32),
                    np.repeat(res.reward * cfg.reward_scale, n).astype(np.float32),
                    res.obs.reshape(-1, OBS_DIM), np.repeat(res.terminated, n).astype(np.float32),
                )
                run.env_steps += env.num_envs
                results.append(res)
            if len(buf) >= max(acfg.warmup, acfg.batch_size):
                for _ in range(acfg.updates_per_step):
                    closs, aloss = update(agent, buf.sample(acfg.batch_size, run.rng), run.torch_gen)
                    run.loss_acc[0] += closs
                    run.loss_acc[1] += 1
                    if aloss is not None:
                        run.loss_acc[2] += aloss
                        run.loss_acc[3] += 1
            ended = [np.flatnonzero(res.terminated | res.truncated) for res in results]
            for src, res in zip(stepped, results):
                obs[src.index] = res.obs
            if progress and time.perf_counter() - shown > 1.0:
                shown = time.perf_counter()
                bar.set_postfix_str(f"{run.env_steps} env steps", refresh=True)
            n_ended = sum(e.size for e in ended)
            if not n_ended:
                continue
            wall = time.perf_counter() - t_start
            closs = run.loss_acc[0] / run.loss_acc[1] if run.loss_acc[1] else None
            aloss = run.loss_acc[2] / run.loss_acc[3] if run.loss_acc[3] else None
            run.loss_acc = [0.0, 0, 0.0, 0]
            for src, res, idx in zip(stepped, results, ended):
                for i in idx:
                    run.episodes_done += 1
                    success = bool(res.episode["success"][i])
                    line = {
                        "episode": run.episodes_done, "env_steps": run.env_steps,
                        "reward": float(res.episode["reward"][i]), "success": success,
                        "goal_radius": float(src.env.world.goal_radius), "critic_loss": closs, "actor_loss": aloss,
                        "wall_time": round(wall, 3),
                    }
                    if mixture:
                        line["source"] = src.source
                    if cfg.randomized:
                        line["dynamics"] = [float(x) for x in src.env.dynamics[i]]
                    src.stats[0] += success
                    src.stats[1] += 1
                    log_fh.write(json.dumps(line) + "\n")
                    run.log_lines += 1
            bar.update(n_ended)
            for src, idx in zip(stepped, ended):
                if idx.size:
                    obs[src.index] = run.reset(src, idx)
            radius = goal_radius_at(cfg, run.episodes_done)
            for src in run.sources:
                src.env.set_goal_radius(radius)
            if run.episodes_done >= run.next_eval or run.episodes_done >= cfg.episodes:
                run.next_eval += cfg.eval_every
                last_eval = _evaluate(run, out)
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
