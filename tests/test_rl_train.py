"""Training: log contract, exact resumption after a kill, atomic checkpoints, CLI, and (slow) learning."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from formctl.cli import main as cli
from formctl.errors import CheckpointError, ConfigError
from formctl.rl.env import EnvConfig
from formctl.rl.residual import load_checkpoint_file, load_corrector, shipped_path
from formctl.rl.td3 import Agent, AlgoConfig, ReplayBuffer
from formctl.rl.train import TrainConfig, goal_radius_at, train

LOG_KEYS = {"episode", "env_steps", "reward", "success", "goal_radius", "critic_loss", "actor_loss", "wall_time"}
EVAL_KEYS = {"episode", "env_steps", "success_rate", "mean_reward", "formation_error", "collisions"}


def tiny(algo="td3", **kw):
    base = dict(
        algo=AlgoConfig.preset(algo, warmup=100, batch_size=32, buffer_size=20_000, hidden=(16, 16)),
        env=EnvConfig(horizon=25), episodes=8, num_envs=2, eval_every=4, eval_episodes=2, checkpoint_every=2,
    )
    base.update(kw)
    return TrainConfig(**base)


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


class Killed(Exception):
    pass


#: A mixture of three sources (sub-batches 2, 1, 1), phased in, with per-episode randomised dynamics.
MIXTURE = dict(num_envs=4, scenarios="random=2,family:swap,family:gap", randomize_mismatch=0.2, randomize_noise=0.5,
               eval_scenarios="train")


@pytest.mark.parametrize("algo, mixture", [("td3", False), ("ddpg", False), ("td3", True), ("ddpg", True)])
def test_resume_after_a_kill_reproduces_the_uninterrupted_run(tmp_path, algo, mixture):
    cfg = tiny(algo, **(MIXTURE if mixture else {}))
    full = tmp_path / "full"
    train(cfg, full, progress=False)

    cut = tmp_path / "cut"

    def kill(done):
        if done >= 4:
            raise Killed  # simulates a kill right after the checkpoint at 4 episodes

    with pytest.raises(Killed):
        train(cfg, cut, progress=False, on_checkpoint=kill)
    state = load_checkpoint_file(cut / "checkpoint.pt")
    assert state["counters"]["episodes_done"] == 4
    train(None, cut, resume=True, progress=False)

    a, b = load_checkpoint_file(full / "checkpoint.pt"), load_checkpoint_file(cut / "checkpoint.pt")
    assert a["counters"] == {**b["counters"], "wall": a["counters"]["wall"]}
    for ea, eb in zip(a["envs"], b["envs"], strict=True):  # every sub-environment, exactly
        for key in ("poses", "k", "ep_reward", "goals", "obstacles") + (("dynamics",) if mixture else ()):
            assert torch.equal(ea[key], eb[key]), key
        assert ea["rngs"] == eb["rngs"]
    if mixture:
        assert {r["source"] for r in _lines(full / "log.jsonl")} == {"random", "family:swap", "family:gap"}
    for key in ("actor", "critics", "actor_target", "critics_target"):
        for name, t in a["agent"][key].items():
            assert torch.equal(t, b["agent"][key][name]), (key, name)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]  # noqa: E731
    assert strip(_lines(full / "log.jsonl")) == strip(_lines(cut / "log.jsonl"))
    assert _lines(full / "eval.jsonl") == _lines(cut / "eval.jsonl")


def test_run_folder_follows_the_logging_contract(tmp_path):
    cfg = tiny()
    train(cfg, tmp_path, progress=False)
    log = _lines(tmp_path / "log.jsonl")
    assert len(log) == 8 and [r["episode"] for r in log] == list(range(1, 9))
    for r in log:
        assert set(r) == LOG_KEYS
        assert isinstance(r["success"], bool) and isinstance(r["env_steps"], int)
        assert r["critic_loss"] is None or isinstance(r["critic_loss"], float)
    assert np.all(np.diff([r["env_steps"] for r in log]) >= 0)
    ev = _lines(tmp_path / "eval.jsonl")
    assert [r["episode"] for r in ev] == [4, 8] and all(set(r) == EVAL_KEYS for r in ev)
    for name in ("learning_curve.png", "checkpoint.pt", "config.json", "best.pt"):
        assert (tmp_path / name).stat().st_size > 0
    assert TrainConfig.from_dict(json.loads((tmp_path / "config.json").read_text())) == cfg
    load_corrector(tmp_path / "best.pt")
    load_corrector(tmp_path / "checkpoint.pt")
    with pytest.raises(ConfigError, match="already holds"):
        train(cfg, tmp_path, progress=False)


def test_curriculum_shrinks_the_goal_radius_linearly():
    cfg = TrainConfig(episodes=100, curriculum_fraction=0.5)
    assert goal_radius_at(cfg, 0) == 0.5
    assert goal_radius_at(cfg, 25) == pytest.approx(0.34)
    assert goal_radius_at(cfg, 50) == pytest.approx(0.18)
    assert goal_radius_at(cfg, 90) == pytest.approx(0.18)


def test_a_checkpoint_killed_mid_write_leaves_the_previous_one_intact(tmp_path, monkeypatch):
    cfg = tiny(episodes=4)
    train(cfg, tmp_path, progress=False)
    before = (tmp_path / "checkpoint.pt").read_bytes()
    real_save = torch.save

    def dying_save(obj, fh, *a, **k):
        real_save({"format": "partial"}, fh)  # some bytes reach the temporary file ...
        raise KeyboardInterrupt  # ... and the process is killed

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        train(cfg.__class__(**{**cfg.__dict__, "episodes": 8}), tmp_path, resume=True, progress=False)
    monkeypatch.setattr(torch, "save", real_save)
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    assert load_checkpoint_file(tmp_path / "checkpoint.pt")["counters"]["episodes_done"] == 4
    assert not list(tmp_path.glob(".checkpoint.pt.*"))


def test_resume_refuses_a_policy_file(tmp_path):
    cfg = tiny(episodes=4)
    train(cfg, tmp_path, progress=False)
    (tmp_path / "checkpoint.pt").write_bytes((tmp_path / "best.pt").read_bytes())
    with pytest.raises(CheckpointError, match="policy file"):
        train(None, tmp_path, resume=True, progress=False)


def test_cli_train_then_eval(tmp_path, capsys):
    run = tmp_path / "run"
    rc = cli(["train", "--algo", "ddpg", "--episodes", "4", "--batch", "2", "--out", str(run), "--warmup", "100",
              "--hidden", "16,16", "--eval-every", "4", "--eval-episodes", "2", "--buffer-size", "20000",
              "--checkpoint-every", "2", "--no-progress"])
    assert rc == 0 and (run / "best.pt").exists()
    rc = cli(["train", "--resume", str(run), "--episodes", "6", "--no-progress"])
    assert rc == 0 and len(_lines(run / "log.jsonl")) == 6
    extended = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert extended.episodes == 6 and extended.curriculum_fraction == pytest.approx(0.5 * 4 / 6)
    assert goal_radius_at(extended, 1) == pytest.approx(goal_radius_at(tiny(episodes=4), 1))
    out = tmp_path / "ev"
    rc = cli(["eval", str(run / "best.pt"), "--episodes", "3", "--out", str(out), "--mismatch", "gain_v=0.9"])
    assert rc == 0
    table = json.loads((out / "table.json").read_text())
    assert set(table["columns"]) == {"success", "reward", "steps_success", "time_to_goal", "formation_error", "collisions"}
    assert len(list(out.glob("episode_*.npz"))) == 3
    assert "success %" in capsys.readouterr().out
    assert cli(["eval", "paper", "--episodes", "2", "--out", str(tmp_path / "g"), "--mismatch", "bogus=1"]) == 2
    assert cli(["train", "--controller", "random", "--out", str(tmp_path / "x")]) == 2
    assert cli(["train", "--reward", "obstacle", "--out", str(tmp_path / "y")]) == 2
    assert cli(["train", "--reward", "colour=1", "--out", str(tmp_path / "z")]) == 2
    junk = tmp_path / "junk.pt"
    junk.write_text("junk\n")
    assert cli(["eval", str(junk), "--episodes", "1", "--out", str(tmp_path / "j")]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err


def td_error(agent, batch):
    with torch.no_grad():
        q2 = agent.critics_target(batch.next_obs, agent.actor_target(batch.next_obs)).min(0).values
        y = batch.rew + agent.cfg.gamma * (1 - batch.done) * q2
        return float(((agent.critics(batch.obs, batch.act) - y) ** 2).mean())


@pytest.mark.slow
def test_short_training_learns(tmp_path):
    """A real (about a minute) TD3 run: the critic's loss falls and the evaluated return beats both a
    random residual and the untrained policy (which is the guidance law alone) on unseen scenarios."""
    from formctl.correctors import RandomResidual
    from formctl.rl.train import evaluate_policy

    cfg = TrainConfig(
        algo=AlgoConfig(warmup=2000, batch_size=128, buffer_size=200_000, hidden=(64, 64), actor_warmup=300,
                        action_l2=0.1),
        env=EnvConfig(horizon=100), episodes=700, num_envs=16, eval_every=700, eval_episodes=16,
        checkpoint_every=700, seed=1, goal_radius_start=0.18,
    )
    train(cfg, tmp_path, progress=False)
    # The critic has learned: its TD error on its own replay data is far below an untrained critic's.
    state = load_checkpoint_file(tmp_path / "checkpoint.pt")
    buf = ReplayBuffer(cfg.algo.buffer_size)
    buf.load_state(state["buffer"])
    batch = buf.sample(4096, np.random.default_rng(0))
    trained_agent, fresh = Agent(cfg.algo), Agent(cfg.algo)
    trained_agent.load_training_state(state["agent"])
    assert td_error(trained_agent, batch) < 0.5 * td_error(fresh, batch)
    seeds = [cfg.eval_seed + 100 + i for i in range(16)]  # not the run's own evaluation set
    trained = evaluate_policy(load_corrector(tmp_path / "checkpoint.pt"), cfg.env, seeds)
    untrained = evaluate_policy(None, cfg.env, seeds)
    random = evaluate_policy(RandomResidual(bound=1.0, seed=0), cfg.env, seeds)
    assert trained["mean_reward"] > random["mean_reward"]
    assert trained["mean_reward"] > untrained["mean_reward"]


def test_sigkill_mid_training_then_resume_reproduces_the_uninterrupted_run(tmp_path):
    """A real ``kill -9`` of ``formctl train`` at an arbitrary moment, then ``--resume``."""
    import os
    import signal
    import subprocess
    import sys
    import time

    args = ["train", "--algo", "td3", "--episodes", "8", "--batch", "2", "--warmup", "100", "--hidden", "16,16",
            "--buffer-size", "20000", "--eval-every", "4", "--eval-episodes", "2", "--checkpoint-every", "1",
            "--actor-warmup", "100", "--action-l2", "0.1", "--seed", "3", "--no-progress"]
    full = tmp_path / "full"
    assert cli([*args, "--out", str(full)]) == 0

    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "formctl.cli", *args, "--out", str(cut)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while not (cut / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.2)  # somewhere between checkpoints
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert load_checkpoint_file(cut / "checkpoint.pt")["counters"]["episodes_done"] < 8
    assert cli(["train", "--resume", str(cut), "--no-progress"]) == 0

    a, b = load_checkpoint_file(full / "checkpoint.pt"), load_checkpoint_file(cut / "checkpoint.pt")
    assert a["counters"] == {**b["counters"], "wall": a["counters"]["wall"]}
    for key in ("actor", "critics", "actor_target", "critics_target"):
        for name, t in a["agent"][key].items():
            assert torch.equal(t, b["agent"][key][name]), (key, name)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]  # noqa: E731
    assert strip(_lines(full / "log.jsonl")) == strip(_lines(cut / "log.jsonl"))


def test_init_from_a_policy_starts_the_actor_there_and_the_critics_fresh(tmp_path):
    shipped = load_corrector(shipped_path("td3"))
    algo = AlgoConfig.preset("td3", warmup=60, batch_size=32, buffer_size=20_000, actor_warmup=10_000)
    cfg = replace(tiny(episodes=4), algo=algo, init_actor="residual-td3")
    train(cfg, tmp_path / "ft", progress=False)
    ckpt = load_checkpoint_file(tmp_path / "ft" / "checkpoint.pt")
    assert ckpt["config"]["init_actor"] == "residual-td3"
    # only critic updates ran (actor_warmup): the actor and its target are still the shipped actor
    for key in ("actor", "actor_target"):
        for name, t in shipped.actor.state_dict().items():
            assert torch.equal(ckpt["agent"][key][name], t), (key, name)
    torch.manual_seed(cfg.seed)  # the run's own initialisation (TrainingRun seeds torch with cfg.seed)
    fresh = Agent(algo).critics.state_dict()
    trained = ckpt["agent"]["critics"]
    assert any(not torch.equal(trained[k], fresh[k]) for k in fresh)  # the critics learned from scratch
    # the same file by path gives the same start
    cfg2 = replace(cfg, init_actor=str(tmp_path / "ft" / "checkpoint.pt"))
    train(cfg2, tmp_path / "ft2", progress=False)
    again = load_checkpoint_file(tmp_path / "ft2" / "checkpoint.pt")["agent"]["actor"]
    assert all(torch.equal(again[k], t) for k, t in shipped.actor.state_dict().items())


def test_init_from_refuses_another_architecture_or_a_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="--hidden 128,128"):
        train(tiny(init_actor="residual-td3"), tmp_path / "a", progress=False)  # tiny() has 16,16 layers
    algo = AlgoConfig.preset("td3", warmup=60, batch_size=32, buffer_size=20_000)
    with pytest.raises(ConfigError, match="--residual-scale 1.0"):
        train(replace(tiny(env=EnvConfig(horizon=25, residual_scale=0.5)), algo=algo, init_actor="residual-td3"),
              tmp_path / "b", progress=False)
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        train(replace(tiny(), algo=algo, init_actor=str(tmp_path / "missing.pt")), tmp_path / "c", progress=False)
    with pytest.raises(ConfigError, match="not a trained policy"):
        train(replace(tiny(), algo=algo, init_actor="random"), tmp_path / "d", progress=False)


@pytest.mark.parametrize("value", ["0", "-1e-4", "nan", "inf"])
def test_cli_refuses_a_bad_actor_learning_rate(tmp_path, capsys, value):
    rc = cli(["train", "--episodes", "2", "--out", str(tmp_path / "r"), f"--actor-lr={value}", "--no-progress"])
    assert rc == 2
    assert "--actor-lr" in capsys.readouterr().err
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_actor_learning_rate_reaches_the_optimiser():
    cfg = AlgoConfig.preset("ddpg", actor_lr=3e-5)
    assert Agent(cfg).actor_opt.param_groups[0]["lr"] == 3e-5
    assert Agent(AlgoConfig.preset("td3")).actor_opt.param_groups[0]["lr"] == 3e-4
