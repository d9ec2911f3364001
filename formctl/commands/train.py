"""``formctl train``: train a residual TD3 or DDPG policy over a guidance law (see docs/rl.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from formctl.commands.backend import add_backend_args, executor_kwargs
from formctl.commands.common import add_episode_args, add_pipeline_args, positive_int, seed_int
from formctl.errors import CheckpointError, ConfigError
from formctl.runfolder import MANIFEST, RunFolder, check_out_path, settings_diff

RUN_FILES = ("checkpoint.pt", "log.jsonl", "eval.jsonl", "config.json", "best.pt", "learning_curve.png")
#: Settings a resumed or rerun training may change without being another run.
FREE_KEYS = ("episodes", "curriculum_fraction", "max_minutes")
#: The flag behind each configuration key, for messages.
FLAGS = {"num_envs": "--batch", "algo.algo": "--algo", "algo.hidden": "--hidden", "seed": "--seed",
         "algo.warmup": "--warmup", "env.guidance": "--guidance", "env.filter": "--filter", "scenarios": "--scenarios",
         "eval_scenarios": "--eval-scenarios", "randomize_mismatch": "--randomize-mismatch",
         "randomize_noise": "--randomize-noise", "phase_in": "--no-phase-in", "init_actor": "--init-from"}
_DEFAULTS: dict[str, object] = {}


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``train``."""
    p = sub.add_parser("train", help="train a residual TD3/DDPG policy (needs the rl extra)")
    p.add_argument("--algo", default="td3", choices=("td3", "ddpg"), help="learning algorithm")
    add_episode_args(p, default_out="runs/train")
    add_pipeline_args(p)
    p.set_defaults(episodes=2000, batch=16)
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR from its checkpoint")
    p.add_argument("--mismatch", default=None, help="model mismatch, e.g. gain_v=0.8,bias_omega=0.1,slip=0.2")
    p.add_argument("--reward", default=None, help="reward weights of Eq. (8), e.g. obstacle=5,robot_collision=5")
    p.add_argument("--residual-scale", type=float, default=1.0, help="residual bound as a fraction of (v_max, omega_max)")
    p.add_argument("--action-l2", type=float, default=0.0, help="weight of mean(a^2) in the actor loss")
    p.add_argument("--actor-warmup", type=int, default=0, help="critic-only updates before the actor learns")
    p.add_argument("--init-from", default=None, metavar="POLICY",
                   help="start the actor from this policy file, training checkpoint or shipped policy "
                        "(residual-td3, residual-ddpg, residual-td3-virtual) to fine-tune it; the critics start "
                        "fresh (give --actor-warmup)")
    p.add_argument("--actor-lr", type=float, default=None,
                   help="actor learning rate (default: the algorithm's, 3e-4; lower it to fine-tune)")
    p.add_argument("--warmup", type=int, default=5000, help="random-action transitions before updates")
    p.add_argument("--hidden", default="128,128", help="hidden layer widths, comma-separated")
    p.add_argument("--updates-per-step", type=int, default=1, help="gradient updates per batched step")
    p.add_argument("--buffer-size", type=int, default=1_000_000, help="replay buffer capacity (transitions)")
    p.add_argument("--eval-every", type=int, default=200, help="episodes between evaluations")
    p.add_argument("--eval-episodes", type=int, default=20, help="scenarios per evaluation")
    p.add_argument("--checkpoint-every", type=int, default=200, help="episodes between checkpoints")
    p.add_argument("--minutes", type=float, default=None, help="stop (resumably) after this much wall time")
    p.add_argument("--no-buffer", action="store_true", help="leave the replay buffer out of checkpoints")
    p.add_argument("--horizon", type=positive_int, default=None, help="steps per training episode (default: the scenario's)")
    p.add_argument("--scenarios", default="random", metavar="SPEC",
                   help="training scenario sources with weights (shares of --batch), e.g. "
                        "random=0.4,family:ring=0.1,family:gap; 'mixture' = random 0.4 + every family (docs/rl.md)")
    p.add_argument("--no-phase-in", action="store_true",
                   help="step every source from the start, instead of phasing in the sources after the first over "
                        "the curriculum")
    p.add_argument("--randomize-mismatch", type=float, default=0.0, metavar="R",
                   help="per-episode actuator mismatch: gains in [1-R, 1+R], biases and slip scaled by R; 0 is off")
    p.add_argument("--randomize-noise", type=float, default=0.0, metavar="P",
                   help="probability that a training episode has the disturbance; 0 is off")
    p.add_argument("--eval-scenarios", default="random", metavar="SPEC",
                   help="sources of the periodic evaluation, comma-separated ('train': the training sources); "
                        "best.pt is selected on their mean success")
    p.add_argument("--seeds", type=seed_int, nargs="+", default=None, metavar="S",
                   help="train these seeds in parallel, each in OUT/seed_<S>/ (resumable), then evaluate them together")
    p.add_argument("--test-episodes", type=int, default=20,
                   help="with --seeds: test episodes per seed (random scenarios from seed 10000); 0 skips")
    add_backend_args(p)
    p.set_defaults(func=main)
    _DEFAULTS.update(vars(p.parse_args([])))


def _flat(d: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _settings(cfg) -> dict:  # noqa: ANN001 - TrainConfig
    return {k: v for k, v in cfg.as_dict().items() if k not in FREE_KEYS}


def _fingerprint(cfg) -> str:  # noqa: ANN001 - TrainConfig
    """The run folder's scenario entry: ``random-training``, or the mixture's sources."""
    from formctl.rl.mixture import describe_mixture

    if [s for s, _ in cfg.scenarios] == ["random"]:
        return "random-training"
    return f"mixture-training:{describe_mixture(cfg.scenarios)}"


def _changed_flags(args: argparse.Namespace, saved) -> list[str]:  # noqa: ANN001 - TrainConfig
    """Settings given on the command line that differ from the saved run's (``key: old -> new``)."""
    ns = argparse.Namespace(**{**vars(args), **{k: v for k, v in _DEFAULTS.items() if k != "func"}})
    given = _flat(_settings(_config(args)))
    default = _flat(_settings(_config(ns)))
    old = _flat(_settings(saved))
    keys = [k for k in given if given[k] != default.get(k) and given[k] != old.get(k)]
    return [f"{FLAGS.get(k, k)}: {line.split(': ', 1)[1]}" for k in keys for line in settings_diff(old[k], given[k])]


def _resume(args: argparse.Namespace):  # noqa: ANN202 - (TrainConfig, Path)
    from formctl.rl.residual import CHECKPOINT_FORMAT, load_checkpoint_file
    from formctl.rl.train import TrainConfig

    out = Path(args.resume)
    if out.is_file():
        raise ConfigError(f"--resume: {out} is a file; give the training run folder (a policy file is used with "
                          "--controller or eval)")
    if not (out / "checkpoint.pt").exists():
        if (out / MANIFEST).exists():
            raise ConfigError(f"--resume: {out} has no checkpoint yet (stopped before its first one); rerun it "
                              f"without --resume to start it again")
        raise ConfigError(f"--resume: no training run in {out} (no checkpoint.pt)")
    state = load_checkpoint_file(out / "checkpoint.pt")
    if state.get("format") != CHECKPOINT_FORMAT or "config" not in state:
        raise CheckpointError(f"--resume: {out / 'checkpoint.pt'} is a policy file, not a training checkpoint")
    saved = TrainConfig.from_dict(state["config"])
    changed = _changed_flags(args, saved)
    if changed:
        raise ConfigError(f"--resume: the run in {out} was started with other settings ({'; '.join(changed)}); drop "
                          "those flags to continue it, or start a new run with --out")
    if (out / MANIFEST).exists():
        RunFolder(out, "train", _settings(saved), _fingerprint(saved), RUN_FILES, flag="--resume")
    episodes = args.episodes if args.episodes != _DEFAULTS.get("episodes") else saved.episodes
    return TrainConfig.from_dict({**saved.as_dict(), "episodes": episodes}), out


def _config(args: argparse.Namespace):  # noqa: ANN202 - TrainConfig (imported lazily)
    from formctl.rl.env import EnvConfig
    from formctl.rl.mismatch import parse_mismatch
    from formctl.rl.td3 import AlgoConfig
    from formctl.rl.train import TrainConfig

    if args.controller is not None:
        raise ConfigError("--controller: train learns the corrector itself; give --guidance only")
    try:
        hidden = tuple(int(h) for h in args.hidden.split(","))
    except ValueError:
        raise ConfigError(f"--hidden: expected comma-separated integers, got {args.hidden!r}") from None
    reward: dict[str, float] = {}
    for item in (args.reward.split(",") if args.reward else []):
        key, sep, val = item.partition("=")
        try:
            reward[key.strip()] = float(val)
        except ValueError:
            raise ConfigError(f"--reward: {item!r} is not KEY=NUMBER") from None
        if not sep:
            raise ConfigError(f"--reward: {item!r} is not KEY=NUMBER")
    env = EnvConfig(
        guidance=args.guidance, filter=args.filter, solver=args.solver, projection=args.projection, alpha=args.alpha,
        gate=args.gate, noise=args.noise, mismatch=parse_mismatch(args.mismatch).as_dict() if args.mismatch else {},
        residual_scale=args.residual_scale, reward=reward, horizon=args.horizon,
    )
    algo = AlgoConfig.preset(
        args.algo, warmup=args.warmup, hidden=hidden, updates_per_step=args.updates_per_step,
        actor_warmup=args.actor_warmup, action_l2=args.action_l2, buffer_size=args.buffer_size,
        **({} if args.actor_lr is None else {"actor_lr": args.actor_lr}),
    )
    return TrainConfig(
        algo=algo, env=env, episodes=args.episodes, num_envs=args.batch, seed=args.seed, eval_every=args.eval_every,
        eval_episodes=args.eval_episodes, checkpoint_every=args.checkpoint_every, save_buffer=not args.no_buffer,
        max_minutes=args.minutes, scenarios=args.scenarios, phase_in=not args.no_phase_in,
        randomize_mismatch=args.randomize_mismatch, randomize_noise=args.randomize_noise,
        eval_scenarios=args.eval_scenarios, init_actor=args.init_from,
    )


def main(args: argparse.Namespace) -> int:
    """Train, or resume with ``--resume DIR`` (the saved configuration is used; ``--episodes`` may extend it)."""
    try:
        from formctl.rl.train import train
    except ModuleNotFoundError as exc:
        raise ConfigError(f"train: needs {exc.name!r}; install formctl[rl]") from None
    if args.seeds is not None:
        return _train_seeds(args)
    if args.resume is not None:
        cfg, out = _resume(args)
        result = train(cfg, out, resume=True, progress=not args.no_progress)
    else:
        cfg = _config(args)
        out = check_out_path(args.out)
        folder = RunFolder(out, "train", _settings(cfg), _fingerprint(cfg), RUN_FILES, overwrite=args.overwrite)
        if folder.resumed:
            if (out / "checkpoint.pt").exists():
                raise ConfigError(f"--out: {out} already holds this training run; continue it with --resume {out}")
            for name in RUN_FILES:  # stopped before its first checkpoint: nothing to keep, start over
                (out / name).unlink(missing_ok=True)
        result = train(cfg, out, progress=not args.no_progress)
    ev = result["last_eval"]
    if ev:
        print(
            f"{cfg.algo.algo}: {result['episodes']} episodes, {result['env_steps']} env steps, "
            f"{result['wall_time']:.0f} s; last evaluation: success {100 * ev['success_rate']:.1f} %, "
            f"reward {ev['mean_reward']:.1f}, collisions/ep {ev['collisions']:.2f}"
        )
    print(f"run folder: {out} (checkpoint.pt, best.pt, log.jsonl, eval.jsonl, learning_curve.png)")
    return 0


def train_cell(config: dict[str, Any], folder: str) -> dict[str, Any]:
    """Train one seed in ``folder`` (an executor cell): start, resume an unfinished run, or reuse a finished one.

    A folder holding a run with another configuration is refused (``--overwrite`` clears it).
    """
    from formctl.rl.residual import load_checkpoint_file
    from formctl.rl.train import TrainConfig, train

    cfg = TrainConfig.from_dict(config)
    out = Path(folder)
    ckpt = out / "checkpoint.pt"
    if ckpt.exists():
        state = load_checkpoint_file(ckpt)
        saved = TrainConfig.from_dict(state["config"])
        if saved.as_dict() != cfg.as_dict():
            raise ConfigError(f"--out: {out} holds a training run with other settings; pass --overwrite")
        if state["counters"]["episodes_done"] >= cfg.episodes:
            return {"seed": cfg.seed, "episodes": state["counters"]["episodes_done"], "reused": True}
        result = train(None, out, resume=True, progress=False)
    else:
        for name in RUN_FILES:  # killed before its first checkpoint: nothing to resume from
            (out / name).unlink(missing_ok=True)
        result = train(cfg, out, progress=False)
    return {"seed": cfg.seed, "episodes": result["episodes"], "reused": False}


def _train_seeds(args: argparse.Namespace) -> int:
    """``--seeds``: one training cell per seed, then one evaluation cell per seed's best policy, one table."""
    from dataclasses import replace

    from formctl.analysis.tables import Row, table_markdown, write_table
    from formctl.builder import PipelineSpec
    from formctl.sweep.cells import evaluate_cell
    from formctl.sweep.executor import Cell, raise_failures, run_cells

    if args.resume is not None:
        raise ConfigError("--resume: not with --seeds (rerunning the same --seeds command resumes every seed)")
    if len(set(args.seeds)) != len(args.seeds):
        raise ConfigError("--seeds: repeated seed")
    if args.test_episodes < 0:
        raise ConfigError(f"--test-episodes: must be >= 0, got {args.test_episodes}")
    base = _config(args)
    out = Path(args.out)
    cells = []
    for s in args.seeds:
        folder = out / f"seed_{s}"
        if args.overwrite:
            for name in RUN_FILES:
                (folder / name).unlink(missing_ok=True)
        cells.append(Cell(f"seed_{s}", train_cell, {"config": replace(base, seed=s).as_dict(), "folder": str(folder)}))
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    ex = executor_kwargs(args)
    results = run_cells(cells, progress=not args.no_progress, log=log, desc="train", **ex)
    raise_failures(results, "train")
    print(f"trained seeds {', '.join(map(str, args.seeds))} in {out}/seed_<S>/")
    if args.test_episodes == 0:
        return 0
    cond = "disturbed" if args.noise else "nominal"
    evals = []
    for s in args.seeds:
        spec = PipelineSpec(guidance=args.guidance, controller=str((out / f"seed_{s}" / "best.pt").resolve()),
                            filter=args.filter, solver=args.solver, projection=args.projection, alpha=args.alpha,
                            noise=args.noise, gate=args.gate)
        evals.append(Cell(f"seed_{s}/test", evaluate_cell, {
            "folder": str(out / f"seed_{s}" / "test"), "spec": spec.as_dict(), "scenario": "random",
            "episodes": args.test_episodes, "seed": 10_000, "horizon": None, "batch": 50, "overwrite": args.overwrite}))
    tested = run_cells(evals, progress=not args.no_progress, log=log, desc="test", **ex)
    raise_failures(tested, "train (test episodes)")
    rows = []
    for s, c in zip(args.seeds, evals):
        eps = [{**e, "file": f"seed_{s}/test/{e['file']}"} for e in tested[c.key].value]
        rows.append(Row(name=f"seed {s}", condition=cond, spec=c.kwargs["spec"], episodes=eps,
                        wall_time=tested[c.key].wall_s))
    if len(rows) > 1:
        rows.append(Row(name="all seeds", condition=cond, spec={**rows[0].spec, "controller": "best.pt of each seed"},
                        episodes=[e for r in rows for e in r.episodes]))
    write_table(out, "train_seeds", rows, (), {"seeds": list(args.seeds), "train": base.as_dict(),
                                               "test_episodes": args.test_episodes, "test_seed": 10_000})
    print(table_markdown(rows, keys=("success", "reward", "time_to_goal", "formation_error", "collisions")))
    print(f"wrote {out / 'train_seeds.md'}, .csv and .json")
    return 0
