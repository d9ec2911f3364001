"""Gymnasium and PettingZoo conformance, the residual step against the simulator, mismatch."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from formctl.builder import PipelineSpec, build_pipeline
from formctl.errors import ConfigError
from formctl.generators import random_scenario
from formctl.rl.env import (
    ENV_ID,
    EnvConfig,
    FormationVecEnv,
    MultiFormationEnv,
    MultiFormationParallelEnv,
    scale_action,
)
from formctl.rl.mismatch import Mismatch, MismatchPlant, parse_mismatch
from formctl.simulator import simulate
from formctl.world import build_world


def test_gymnasium_check_env_passes():
    env = MultiFormationEnv(EnvConfig(horizon=30))
    check_env(env, skip_render_check=True)


def test_registered_id_builds_the_env():
    import gymnasium as gym

    env = gym.make(ENV_ID, config=EnvConfig(horizon=5))
    obs, _ = env.reset(seed=3)
    assert obs.shape == (12, 18)


def test_pettingzoo_parallel_api_test_passes():
    env = MultiFormationParallelEnv(EnvConfig(horizon=20))
    parallel_api_test(env, num_cycles=25)


def test_every_observation_lies_in_its_space_with_declared_dtype():
    env = MultiFormationEnv(EnvConfig(horizon=60))
    rng = np.random.default_rng(0)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            assert obs.dtype == env.observation_space.dtype == np.float32
            assert env.observation_space.contains(obs)
            obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, (12, 2)).astype(np.float32))
            assert isinstance(r, float)
            done = term or trunc
    penv = MultiFormationParallelEnv(EnvConfig(horizon=10))
    obs, _ = penv.reset(seed=1)
    for agent, o in obs.items():
        assert penv.observation_space(agent).contains(o) and o.dtype == np.float32


def test_zero_residual_reproduces_the_guidance_only_simulation():
    seeds = [11, 12, 13]
    cfgs = [random_scenario(s) for s in seeds]
    ecfg = EnvConfig(noise=True, horizon=80)
    env = FormationVecEnv(ecfg, cfgs, seeds)
    rewards = np.zeros(3)
    for _ in range(80):
        res = env.step(np.zeros((3, 12, 2)))
        rewards += np.where(res.episode["steps"] <= 80, res.reward, 0)
    pipe = build_pipeline(PipelineSpec(noise=True))
    roll = simulate(build_world(cfgs), pipe, rng=[np.random.default_rng([1, s]) for s in seeds], horizon=80)
    unfinished = ~roll.success
    np.testing.assert_allclose(env.poses[unfinished], roll.poses[unfinished, -1], atol=1e-12)
    np.testing.assert_allclose(res.episode["reward"][unfinished], roll.reward[unfinished], rtol=1e-10)


def test_action_is_scaled_to_the_bounds_in_one_place():
    world = build_world(random_scenario(0))
    a = np.array([[[1.0, -1.0], [2.0, 0.5]]])
    np.testing.assert_allclose(scale_action(a, world), [[[1.4, -2.2], [1.4, 1.1]]])
    np.testing.assert_allclose(scale_action(a, world, 0.5), [[[0.7, -1.1], [0.7, 0.55]]])


def test_terminated_at_success_and_truncated_at_horizon():
    env = FormationVecEnv(EnvConfig(horizon=7), [random_scenario(1)], [1], goal_radius=0.18)
    for k in range(7):
        res = env.step(np.zeros((1, 12, 2)))
        assert not res.terminated[0]
        assert res.truncated[0] == (k == 6)
    env = FormationVecEnv(EnvConfig(horizon=7), [random_scenario(1)], [1], goal_radius=100.0)
    res = env.step(np.zeros((1, 12, 2)))
    assert res.terminated[0] and not res.truncated[0] and res.episode["success"][0]


def test_vec_env_state_round_trip_continues_identically():
    cfgs = [random_scenario(s) for s in (3, 4)]
    a = FormationVecEnv(EnvConfig(noise=True), cfgs, [3, 4])
    rng = np.random.default_rng(5)
    for _ in range(5):
        a.step(rng.uniform(-1, 1, (2, 12, 2)))
    b = FormationVecEnv(EnvConfig(noise=True), [random_scenario(9)] * 2, [0, 0])
    b.set_state(a.get_state())
    act = rng.uniform(-1, 1, (2, 12, 2))
    ra, rb = a.step(act), b.step(act)
    np.testing.assert_array_equal(ra.obs, rb.obs)
    np.testing.assert_array_equal(ra.reward, rb.reward)


def test_mismatch_nominal_equals_the_model_and_gain_scales_speed():
    world = build_world(random_scenario(2))
    u = np.tile([[0.5, 0.3]], (1, 12, 1))
    nominal = MismatchPlant().step(world.start, u, world, np.random.default_rng(0))
    from formctl.dynamics import unicycle_step

    np.testing.assert_array_equal(nominal, unicycle_step(world.start, u, world.dt))
    slow = MismatchPlant(Mismatch(gain_v=0.5, bias_omega=0.1)).step(world.start, u, world, np.random.default_rng(0))
    step = np.linalg.norm(slow[..., :2] - world.start[..., :2], axis=-1)
    np.testing.assert_allclose(step, 0.25 * world.dt)
    dth = np.angle(np.exp(1j * (slow[..., 2] - world.start[..., 2])))
    np.testing.assert_allclose(dth, 0.4 * world.dt, atol=1e-12)
    slip = MismatchPlant(Mismatch(slip=0.5)).step(world.start, u, world, np.random.default_rng(0))
    d = np.linalg.norm(slip[..., :2] - world.start[..., :2], axis=-1)
    assert np.all(d <= 0.5 * world.dt + 1e-12) and np.all(d >= 0.25 * world.dt - 1e-12)


def test_bad_mismatch_and_env_options_are_refused():
    with pytest.raises(ConfigError, match="gain_x"):
        parse_mismatch("gain_x=1")
    with pytest.raises(ConfigError, match="slip"):
        parse_mismatch("slip=1.5")
    with pytest.raises(ConfigError, match="residual_scale"):
        EnvConfig(residual_scale=0)
    with pytest.raises(ConfigError, match="colour"):
        EnvConfig(reward={"colour": 1.0})
    assert parse_mismatch("gain_v=0.8, slip=0.1") == Mismatch(gain_v=0.8, slip=0.1)


def test_stateful_guidance_is_reset_per_environment_and_saved():
    """Over the virtual-structure law (stateful), restarting one env leaves the other's state alone."""
    cfgs = [random_scenario(s) for s in (5, 6)]
    env = FormationVecEnv(EnvConfig(guidance="virtual"), cfgs, [5, 6])
    for _ in range(10):
        env.step(np.zeros((2, 12, 2)))
    before = env.gstate
    env.reset([0], [random_scenario(7)], [7])
    fresh = env.pipeline.guidance.reset(env.world.take([0]), env.world.start[[0]])
    np.testing.assert_array_equal(env.gstate.progress[1], before.progress[1])
    np.testing.assert_array_equal(env.gstate.progress[0], fresh.progress[0])
    w = fresh.paths.shape[2]
    np.testing.assert_array_equal(env.gstate.paths[0, :, :w], fresh.paths[0])
    other = FormationVecEnv(EnvConfig(guidance="virtual"), [random_scenario(9)] * 2, [0, 0])
    other.set_state(env.get_state())
    np.testing.assert_array_equal(other.gstate.progress, env.gstate.progress)
    act = np.zeros((2, 12, 2))
    np.testing.assert_array_equal(env.step(act).obs, other.step(act).obs)


def test_training_under_the_shield_cuts_whole_formations_to_the_guidance():
    """gate='shield' trains under the stateless clearance shield: each formation moves either as
    under the min rule (residual kept) or as under a zero action (residual cut), never a mix."""
    from formctl.safety.safeguard import ClearanceShieldGate

    cfgs, seeds = [random_scenario(s) for s in (21, 22, 23, 24)], [21, 22, 23, 24]
    envs = {g: FormationVecEnv(EnvConfig(gate=g), cfgs, seeds) for g in ("shield", "min-rule")}
    still = FormationVecEnv(EnvConfig(), cfgs, seeds)
    shield = envs["shield"].pipeline.gate
    assert isinstance(shield, ClearanceShieldGate) and shield.projection is envs["shield"].pipeline.projection
    rng = np.random.default_rng(0)
    group = envs["shield"].world.formations.group
    cut_seen = kept_seen = 0
    for _ in range(30):
        act = rng.uniform(-1, 1, (4, 12, 2))
        world, poses = envs["shield"].world, envs["shield"].poses.copy()
        u_g, _ = envs["shield"].pipeline.guidance.command(poses, world, envs["shield"].gstate)
        u_res = scale_action(act, world)
        lam = shield.gate_actions(poses, world, u_g, u_res)
        base = shield.base.gate(poses, world)
        after = {g: e.step(act).obs for g, e in envs.items()} | {"zero": still.step(np.zeros_like(act)).obs}
        for b in range(4):
            for m in range(group.max() + 1):
                rows = group == m
                if np.all(lam[b, rows] == 0) and np.any(base[b, rows] > 0):
                    cut_seen += 1
                    np.testing.assert_allclose(after["shield"][b, rows, :3], after["zero"][b, rows, :3], atol=1e-12)
                else:
                    kept_seen += 1
                    np.testing.assert_allclose(after["shield"][b, rows, :3], after["min-rule"][b, rows, :3], atol=1e-12)
        for e in (*envs.values(), still):  # the three must keep seeing the same state
            e.set_state(envs["shield"].get_state())
    assert cut_seen and kept_seen
