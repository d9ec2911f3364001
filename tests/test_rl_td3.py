"""TD3/DDPG: the preset, the buffer, the update rule on closed-form targets, determinism."""

import dataclasses

import numpy as np
import pytest
import torch

from formctl.errors import ConfigError
from formctl.rl.td3 import Agent, AlgoConfig, Batch, GaussianNoise, OUNoise, ReplayBuffer, update


def test_ddpg_is_td3_with_four_fields_changed():
    td3, ddpg = AlgoConfig.td3(), AlgoConfig.ddpg()
    diff = {f.name for f in dataclasses.fields(AlgoConfig) if getattr(td3, f.name) != getattr(ddpg, f.name)}
    assert diff == {"algo", "n_critics", "target_noise", "policy_delay", "exploration", "exploration_sigma"}
    assert (td3.n_critics, td3.target_noise, td3.target_noise_clip, td3.policy_delay) == (2, 0.2, 0.5, 2)
    assert (ddpg.n_critics, ddpg.target_noise, ddpg.policy_delay, ddpg.exploration) == (1, 0.0, 1, "ou")
    assert (td3.gamma, td3.tau, td3.actor_lr, td3.critic_lr, td3.batch_size, td3.buffer_size) == (
        0.995, 0.005, 3e-4, 8e-4, 256, 1_000_000)
    with pytest.raises(ConfigError, match="algo"):
        AlgoConfig.preset("sac")
    assert AlgoConfig.from_dict(ddpg.as_dict()) == ddpg


def test_replay_buffer_is_a_preallocated_ring():
    buf = ReplayBuffer(5, obs_dim=1, act_dim=1)
    for k in range(3):
        x = np.full((3, 1), k, np.float32)
        buf.add(x, x, np.full(3, k, np.float32), x, np.zeros(3, np.float32))
    assert len(buf) == 5 and buf.pos == 4
    # Writes: rows 0-2 <- 0, rows 3, 4, 0 <- 1, rows 1-3 <- 2 (the oldest are overwritten first).
    np.testing.assert_array_equal(buf.rew, [1, 2, 2, 2, 1])
    batch = buf.sample(64, np.random.default_rng(0))
    assert batch.obs.shape == (64, 1) and batch.obs.dtype == torch.float32
    state = buf.state()
    other = ReplayBuffer(5, obs_dim=1, act_dim=1)
    other.load_state(state)
    np.testing.assert_array_equal(other.rew, buf.rew)
    assert (other.pos, other.size) == (buf.pos, buf.size)


def _batch(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(n, 18, generator=g), torch.rand(n, 2, generator=g) * 2 - 1,
                 torch.randn(n, generator=g), torch.randn(n, 18, generator=g), (torch.rand(n, generator=g) < 0.2).float())


def test_critic_regresses_onto_the_reward_when_every_transition_terminates():
    torch.manual_seed(0)
    cfg = AlgoConfig(hidden=(32, 32), critic_lr=3e-3)
    agent = Agent(cfg)
    b = _batch()
    b = b._replace(done=torch.ones_like(b.done), rew=b.obs[:, 0] * 0.5)  # y = r exactly
    g = torch.Generator().manual_seed(1)
    losses = [update(agent, b, g)[0] for _ in range(300)]
    assert losses[-1] < 0.05 * losses[0]
    q = agent.critics(b.obs, b.act)
    assert q.shape == (2, 64)
    assert torch.allclose(q, b.rew.expand(2, -1), atol=0.15)


def test_actor_updates_every_policy_delay_and_targets_track_slowly():
    torch.manual_seed(0)
    agent = Agent(AlgoConfig(hidden=(16, 16)))
    g = torch.Generator().manual_seed(0)
    before = [p.clone() for p in agent.actor_target.parameters()]
    out = [update(agent, _batch(seed=k), g)[1] for k in range(6)]
    assert [a is None for a in out] == [True, False, True, False, True, False]
    moved = max((p - q).abs().max().item() for p, q in zip(agent.actor_target.parameters(), before))
    assert 0 < moved < 1e-2
    ddpg = Agent(AlgoConfig.ddpg(hidden=(16, 16)))
    assert all(update(ddpg, _batch(seed=k), g)[1] is not None for k in range(3))
    assert len(ddpg.critics.qs) == 1


def test_actor_warmup_holds_the_actor_still():
    agent = Agent(AlgoConfig(hidden=(16, 16), actor_warmup=4))
    w = agent.actor.net[-1].weight.clone()
    g = torch.Generator().manual_seed(0)
    results = [update(agent, _batch(seed=k), g)[1] for k in range(6)]
    assert results[:4] == [None] * 4 and results[5] is not None
    assert not torch.equal(agent.actor.net[-1].weight, w)


def test_untrained_actor_outputs_a_tiny_residual():
    agent = Agent(AlgoConfig())
    a = agent.act(np.random.default_rng(0).normal(0, 5, (100, 18)).astype(np.float32))
    assert a.shape == (100, 2) and np.abs(a).max() < 0.05


def test_updates_are_deterministic_given_the_seeds():
    def run():
        torch.manual_seed(3)
        agent = Agent(AlgoConfig(hidden=(16, 16)))
        g = torch.Generator().manual_seed(4)
        for k in range(4):
            update(agent, _batch(seed=k), g)
        return torch.cat([p.flatten() for p in agent.actor.parameters()])

    assert torch.equal(run(), run())


def test_exploration_noise_statistics():
    rng = np.random.default_rng(0)
    gauss = GaussianNoise((2000, 2), 0.1, rng).sample()
    assert abs(gauss.std() - 0.1) < 0.005
    ou = OUNoise((4000,), 0.2, 0.15, rng)
    xs = np.stack([ou.sample() for _ in range(200)])
    # Stationary OU std: sigma / sqrt(1 - (1 - theta)^2).
    assert abs(xs[-1].std() - 0.2 / np.sqrt(1 - 0.85**2)) < 0.02
    lag1 = np.corrcoef(xs[-2], xs[-1])[0, 1]
    assert abs(lag1 - 0.85) < 0.03
    ou.reset(np.arange(4000) < 10)
    assert np.all(ou.x[:10] == 0)


def _reference_update(agent, opts, batch, g, k):
    """The textbook TD3 step, written plainly (default Adam, one lerp per parameter, full backward)."""
    cfg = agent.cfg
    with torch.no_grad():
        a2 = agent.actor_target(batch.next_obs)
        eps = torch.randn(a2.shape, generator=g) * cfg.target_noise
        a2 = (a2 + eps.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)).clamp(-1.0, 1.0)
        y = batch.rew + cfg.gamma * (1.0 - batch.done) * agent.critics_target(batch.next_obs, a2).min(0).values
    loss = ((agent.critics(batch.obs, batch.act) - y) ** 2).mean(1).sum()
    opts[1].zero_grad()
    loss.backward()
    opts[1].step()
    if k % cfg.policy_delay == 0:
        aloss = -agent.critics.first(batch.obs, agent.actor(batch.obs)).mean()
        opts[0].zero_grad()
        aloss.backward()
        opts[0].step()
        with torch.no_grad():
            for tgt, src in ((agent.actor_target, agent.actor), (agent.critics_target, agent.critics)):
                for tp, p in zip(tgt.parameters(), src.parameters()):
                    tp.lerp_(p, cfg.tau)


def test_the_fast_update_matches_the_textbook_td3_step():
    torch.manual_seed(0)
    fast = Agent(AlgoConfig(hidden=(16, 16)))
    ref = Agent(AlgoConfig(hidden=(16, 16)))
    ref.load_state_dict(fast.state_dict())
    opts = (torch.optim.Adam(ref.actor.parameters(), lr=ref.cfg.actor_lr, foreach=False),
            torch.optim.Adam(ref.critics.parameters(), lr=ref.cfg.critic_lr, foreach=False))
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    for k in range(1, 7):
        update(fast, _batch(seed=k), g1)
        _reference_update(ref, opts, _batch(seed=k), g2, k)
    for (name, p), q in zip(fast.named_parameters(), ref.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6, msg=name)


def test_an_optimiser_state_from_the_single_tensor_adam_still_loads():
    # Checkpoints written before the fused optimiser hold default-Adam state dicts (fused None).
    torch.manual_seed(0)
    old = Agent(AlgoConfig(hidden=(16, 16)))
    old.actor_opt = torch.optim.Adam(old.actor.parameters(), lr=old.cfg.actor_lr)
    old.critic_opt = torch.optim.Adam(old.critics.parameters(), lr=old.cfg.critic_lr)
    g = torch.Generator().manual_seed(0)
    for k in range(4):
        update(old, _batch(seed=k), g)
    state = old.training_state()
    assert state["critic_opt"]["param_groups"][0]["fused"] is None
    new = Agent(AlgoConfig(hidden=(16, 16)))
    new.load_training_state(state)
    assert new.critic_opt.param_groups[0]["fused"] or new.critic_opt.param_groups[0]["foreach"]
    saved = state["critic_opt"]["state"][0]
    loaded = new.critic_opt.state[next(new.critics.parameters())]
    assert torch.equal(loaded["exp_avg"], saved["exp_avg"]) and float(loaded["step"]) == 4
    update(new, _batch(seed=9), g)  # the fused kernel accepts the loaded state
    assert float(loaded["step"]) == 5 and new.n_updates == 5
