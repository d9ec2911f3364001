"""Training on a mixture of scenario sources: validation, sub-batches, phase-in, randomisation, resumption."""

import json

import numpy as np
import pytest
import torch

from formctl.cli import main as cli
from formctl.dynamics import GaussianDisturbance
from formctl.errors import ConfigError
from formctl.families import FAMILIES
from formctl.generators import random_scenario
from formctl.pipeline import UnicyclePlant
from formctl.rl.env import EnvConfig, FormationVecEnv
from formctl.rl.mismatch import BatchMismatchPlant, Mismatch, MismatchPlant
from formctl.rl.mixture import (
    MIXTURE,
    episode_dynamics,
    parse_scenarios,
    phase_in_fraction,
    source_seed,
    sub_batch_sizes,
)
from formctl.rl.residual import load_checkpoint_file
from formctl.rl.td3 import AlgoConfig, ReplayBuffer
from formctl.rl.train import TrainConfig, train
from formctl.world import build_world

SOURCES = ("random", "family:swap", "family:ring:4")


def tiny_mix(**kw):
    base = dict(
        algo=AlgoConfig.preset("td3", warmup=100, batch_size=32, buffer_size=20_000, hidden=(16, 16)),
        env=EnvConfig(horizon=20, gate="goal-fade"), episodes=14, num_envs=5, eval_every=7, eval_episodes=2,
        checkpoint_every=3, scenarios="random=2,family:swap,family:ring:4", randomize_mismatch=0.2,
        randomize_noise=0.5, eval_scenarios="train", seed=4,
    )
    base.update(kw)
    return TrainConfig(**base)


def buffer_of(state):
    buf = ReplayBuffer(20_000)
    buf.load_state(state["buffer"])
    return buf


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]


# ------------------------------------------------------------------ configuration
@pytest.mark.parametrize("spec, match", [
    ("random,nowhere", "'nowhere'"),
    ("random,family:nope", "'family:nope'.*unknown 'nope'"),
    ("family:ring:abc", "'family:ring:abc'.*integer"),
    ("family:gap:99", "'family:gap:99'.*2..8"),
    ("random=0", "weight of 'random'.*> 0"),
    ("random=-1", "weight of 'random'"),
    ("random=x", "weight of 'random' is not a number"),
    ("random,family:gap,random", "'random' appears twice"),
    ("random,,family:gap", "empty entry"),
    ("mixture=2", "preset"),
])
def test_bad_mixtures_are_refused_naming_the_entry(spec, match):
    with pytest.raises(ConfigError, match=match):
        parse_scenarios(spec)
    with pytest.raises(ConfigError, match=match):
        TrainConfig(scenarios=spec)


def test_other_training_settings_are_validated():
    with pytest.raises(ConfigError, match="cannot hold the 8 scenario sources"):
        TrainConfig(scenarios="mixture", num_envs=4)
    with pytest.raises(ConfigError, match="randomize_mismatch"):
        TrainConfig(randomize_mismatch=1.0)
    with pytest.raises(ConfigError, match="randomize_noise"):
        TrainConfig(randomize_noise=1.5)
    with pytest.raises(ConfigError, match="give one of --noise and --randomize-noise"):
        TrainConfig(env=EnvConfig(noise=True), randomize_noise=0.5)
    with pytest.raises(ConfigError, match="eval_scenarios.*'family:bogus'"):
        TrainConfig(eval_scenarios="random,family:bogus")
    with pytest.raises(ConfigError, match="unknown key"):
        TrainConfig.from_dict({**TrainConfig().as_dict(), "scenario": "random"})


def test_mixture_spellings_agree_and_round_trip():
    a = TrainConfig(scenarios="random=0.5,family:gap")
    b = TrainConfig(scenarios=[("random", 0.5), "family:gap"])
    c = TrainConfig(scenarios={"random": 0.5, "family:gap": 1})
    assert a == b == c and a.scenarios == (("random", 0.5), ("family:gap", 1.0))
    assert TrainConfig.from_dict(json.loads(json.dumps(a.as_dict()))) == a
    mix = TrainConfig(scenarios="mixture", num_envs=32, eval_scenarios="train")
    assert [s for s, _ in mix.scenarios] == ["random", *(f"family:{f}" for f in FAMILIES)]
    assert sum(w for _, w in MIXTURE) == pytest.approx(1.0) and dict(MIXTURE)["random"] == 0.4
    assert mix.eval_scenarios == tuple(s for s, _ in mix.scenarios)


def test_the_default_config_writes_no_new_keys():
    d = TrainConfig().as_dict()
    assert set(d) == {"algo", "env", "episodes", "num_envs", "seed", "goal_radius_start", "goal_radius_end",
                      "curriculum_fraction", "reward_scale", "eval_every", "eval_episodes", "eval_seed",
                      "checkpoint_every", "save_buffer", "max_minutes"}
    assert TrainConfig.from_dict(d) == TrainConfig()


def test_sub_batches_follow_the_weights():
    assert sub_batch_sizes([1.0], 16) == [16]
    assert sub_batch_sizes([w for _, w in MIXTURE], 32) == [13, 3, 3, 3, 3, 3, 2, 2]
    for total in range(8, 40):
        sizes = sub_batch_sizes([w for _, w in MIXTURE], total)
        assert sum(sizes) == total and min(sizes) >= 1
    with pytest.raises(ConfigError, match="--batch"):
        sub_batch_sizes([1, 1, 1], 2)


def test_seeds_phase_in_and_dynamics():
    assert source_seed(0, 0, 5) == 10**6 + 5  # the single-source seeds of before
    assert source_seed(2, 3, 5) == 3 * 10**6 + 5 + 3 * 10**9
    assert phase_in_fraction(0, 100) == 0 and phase_in_fraction(50, 100) == 0.5 and phase_in_fraction(300, 100) == 1
    assert phase_in_fraction(0, 0) == 1
    nominal = episode_dynamics({}, False, 0.0, 0.0, 123)
    assert nominal.tolist() == [1, 1, 0, 0, 0, 0]
    rows = np.array([episode_dynamics({"gain_v": 0.9}, False, 0.2, 0.5, s) for s in range(400)])
    assert np.all((rows[:, 0] >= 0.9 * 0.8) & (rows[:, 0] <= 0.9 * 1.2))
    assert np.all(np.abs(rows[:, 3]) <= 0.2) and np.all(np.abs(rows[:, 2]) <= 0.05)
    assert np.all((rows[:, 4] >= 0) & (rows[:, 4] <= 0.1))
    assert 0.4 < rows[:, 5].mean() < 0.6
    assert np.array_equal(rows[7], episode_dynamics({"gain_v": 0.9}, False, 0.2, 0.5, 7))


def test_batch_mismatch_plant_drives_each_environment_as_alone():
    world = build_world([random_scenario(s) for s in range(3)])
    poses = world.start.copy()
    u = np.random.default_rng(0).uniform(-1, 1, poses.shape[:2] + (2,))
    dyn = np.array([[0.8, 1.1, 0.02, -0.1, 0.2, 1.0], [1.0, 1.0, 0.0, 0.0, 0.0, 1.0], [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]])
    got = BatchMismatchPlant(dyn).step(poses, u, world, [np.random.default_rng([1, b]) for b in range(3)])
    for b, plant in enumerate([MismatchPlant(Mismatch(*dyn[0, :5]), GaussianDisturbance()),
                               UnicyclePlant(GaussianDisturbance()), UnicyclePlant()]):
        want = plant.step(poses[b : b + 1], u[b : b + 1], world.take([b]), [np.random.default_rng([1, b])])
        np.testing.assert_array_equal(got[b], want[0])


def test_env_with_per_environment_dynamics_saves_and_restores_them():
    scen = [random_scenario(s) for s in range(2)]
    dyn = np.array([[0.8, 1.0, 0.0, 0.1, 0.0, 1.0], [1.2, 0.9, 0.0, 0.0, 0.1, 0.0]])
    env = FormationVecEnv(EnvConfig(horizon=10), scen, [0, 1], dynamics=dyn)
    a = np.zeros((2, env.n_robots, 2))
    env.step(a)
    state = env.get_state()
    twin = FormationVecEnv(EnvConfig(horizon=10), scen, [0, 1], dynamics=np.ones((2, 6)))
    twin.set_state(state)
    np.testing.assert_array_equal(twin.dynamics, dyn)
    np.testing.assert_array_equal(env.step(a).obs, twin.step(a).obs)
    with pytest.raises(ConfigError, match="dynamics"):
        env.reset([0], [random_scenario(5)], [5])


# ------------------------------------------------------------------ training
def test_a_mixture_trains_pools_every_source_and_is_deterministic(tmp_path, monkeypatch):
    steps: dict[tuple[int, int], int] = {}
    real_step = FormationVecEnv.step

    def counting_step(self, action):
        key = (self.num_envs, self.n_robots)
        steps[key] = steps.get(key, 0) + 1
        return real_step(self, action)

    monkeypatch.setattr(FormationVecEnv, "step", counting_step)
    cfg = tiny_mix()
    train(cfg, tmp_path / "a", progress=False)
    monkeypatch.setattr(FormationVecEnv, "step", real_step)
    state = load_checkpoint_file(tmp_path / "a" / "checkpoint.pt")
    # Sub-batches 3, 1, 1 (weights 2, 1, 1 of 5); every source's robot transitions are pooled in the one buffer.
    shapes = [tuple(e["poses"].shape[:2]) for e in state["envs"]]
    assert [b for b, _ in shapes] == [3, 1, 1] and len(set(shapes)) == 3
    assert set(steps) == set(shapes) and min(steps.values()) > 0
    assert len(buffer_of(state)) == sum(b * n * steps[(b, n)] for b, n in shapes)
    log = _lines(tmp_path / "a" / "log.jsonl")
    assert {r["source"] for r in log} == set(SOURCES)
    assert all(len(r["dynamics"]) == 6 for r in log)
    ev = _lines(tmp_path / "a" / "eval.jsonl")
    assert set(ev[0]["sources"]) == set(SOURCES) and set(ev[0]["train_success"]) == set(SOURCES)
    assert ev[0]["success_rate"] == pytest.approx(np.mean([v["success_rate"] for v in ev[0]["sources"].values()]))
    assert sum(ev[0]["train_episodes"].values()) + sum(ev[1]["train_episodes"].values()) == len(log)
    # Phase-in: the families were stepped on fewer iterations than the random source.
    assert steps[shapes[1]] < steps[shapes[0]] and steps[shapes[2]] < steps[shapes[0]]

    train(cfg, tmp_path / "b", progress=False)
    a, b = load_checkpoint_file(tmp_path / "a" / "checkpoint.pt"), load_checkpoint_file(tmp_path / "b" / "checkpoint.pt")
    for name, t in a["agent"]["actor"].items():
        assert torch.equal(t, b["agent"]["actor"][name])
    assert _strip(log) == _strip(_lines(tmp_path / "b" / "log.jsonl"))


def test_default_training_logs_the_episodes_it_logged_before_mixtures(tmp_path):
    """Recorded with the code before mixtures existed: same scenarios, seeds, random actions and episodes."""
    cfg = TrainConfig(algo=AlgoConfig.preset("td3", warmup=10**6, batch_size=32, buffer_size=20_000, hidden=(16, 16)),
                      env=EnvConfig(horizon=30), episodes=6, num_envs=3, eval_every=6, eval_episodes=1,
                      checkpoint_every=6, seed=7)
    train(cfg, tmp_path, progress=False)
    got = [(r["episode"], r["env_steps"], round(r["reward"], 6), r["success"], r["goal_radius"])
           for r in _lines(tmp_path / "log.jsonl")]
    assert got == [(1, 90, -105.505465, False, 0.5), (2, 90, -69.323645, False, 0.5), (3, 90, -107.349567, False, 0.5),
                   (4, 180, -86.369785, False, 0.18), (5, 180, -99.506027, False, 0.18),
                   (6, 180, -113.624389, False, 0.18)]
    assert "source" not in _lines(tmp_path / "log.jsonl")[0] and "sources" not in _lines(tmp_path / "eval.jsonl")[0]
    assert set(json.loads((tmp_path / "config.json").read_text())) == set(TrainConfig().as_dict())


def test_cli_mixture_flags(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--scenarios", "random,family:swap", "--episodes", "4", "--batch", "3", "--horizon", "15",
            "--warmup", "50", "--hidden", "8,8", "--buffer-size", "5000", "--eval-every", "4", "--eval-episodes", "1",
            "--checkpoint-every", "2", "--eval-scenarios", "train", "--randomize-noise", "0.5", "--gate", "goal-fade",
            "--no-progress", "--out", str(run)]
    assert cli(args) == 0
    cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert cfg.scenarios == (("random", 1.0), ("family:swap", 1.0)) and cfg.randomize_noise == 0.5
    assert cfg.env.gate == "goal-fade" and cfg.eval_scenarios == ("random", "family:swap")
    assert cli(["train", "--resume", str(run), "--episodes", "6", "--no-progress"]) == 0
    assert len(_lines(run / "log.jsonl")) >= 6
    assert cli(["train", "--resume", str(run), "--scenarios", "random,family:gap", "--no-progress"]) == 2
    assert "--scenarios" in capsys.readouterr().err
    assert cli(["train", "--scenarios", "random,family:nope", "--out", str(tmp_path / "x")]) == 2
    assert "'family:nope'" in capsys.readouterr().err
    assert cli(["train", "--gate", "no-regret", "--out", str(tmp_path / "y")]) == 2
