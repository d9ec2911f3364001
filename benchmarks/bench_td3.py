"""TD3 update throughput against a bare PyTorch loop, and environment transitions per second.

Both update loops train the same architecture (actor and twin critics, 2 x 128, batch 256)
on the same replay buffer; the bare loop is the textbook TD3 update written inline with
plain tensors, the library loop is `formctl.rl.td3.update` fed by `ReplayBuffer.sample`.
The ratio is measured in this run, so it does not depend on the machine.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_td3.py [--updates 2000]``
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch
import torch.nn.functional as F

from formctl.generators import random_scenario
from formctl.rl.env import EnvConfig, FormationVecEnv
from formctl.rl.td3 import Agent, AlgoConfig, ReplayBuffer, update


def fill(buf: ReplayBuffer, n: int, rng: np.random.Generator) -> None:
    buf.add(rng.normal(size=(n, 18)).astype(np.float32), rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(size=(n, 18)).astype(np.float32),
            (rng.random(n) < 0.01).astype(np.float32))


def library_stepper(cfg: AlgoConfig, buf: ReplayBuffer):  # noqa: ANN201
    torch.manual_seed(0)
    agent = Agent(cfg)
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)

    def step(i: int) -> None:
        update(agent, buf.sample(cfg.batch_size, rng), gen)

    return step


def bare_stepper(cfg: AlgoConfig, buf: ReplayBuffer):  # noqa: ANN201
    torch.manual_seed(0)
    ref = Agent(cfg)  # only to build the same architecture; everything below is plain torch
    actor, q1, q2 = ref.actor.net, ref.critics.qs[0], ref.critics.qs[1]
    actor_t, q1_t, q2_t = copy.deepcopy(actor), copy.deepcopy(q1), copy.deepcopy(q2)
    a_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
    q_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=cfg.critic_lr)
    scale = ref.actor.obs_scale
    rng = np.random.default_rng(0)
    size = len(buf)

    def step(i: int) -> None:
        idx = rng.integers(0, size, cfg.batch_size)
        o, a, r = torch.from_numpy(buf.obs[idx]) * scale, torch.from_numpy(buf.act[idx]), torch.from_numpy(buf.rew[idx])
        o2, d = torch.from_numpy(buf.next_obs[idx]) * scale, torch.from_numpy(buf.done[idx])
        with torch.no_grad():
            noise = (torch.randn_like(a) * cfg.target_noise).clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
            a2 = (torch.tanh(actor_t(o2)) + noise).clamp(-1, 1)
            x2 = torch.cat([o2, a2], 1)
            y = r + cfg.gamma * (1 - d) * torch.min(q1_t(x2), q2_t(x2)).squeeze(-1)
        x = torch.cat([o, a], 1)
        loss = F.mse_loss(q1(x).squeeze(-1), y) + F.mse_loss(q2(x).squeeze(-1), y)
        q_opt.zero_grad()
        loss.backward()
        q_opt.step()
        if i % cfg.policy_delay == 0:
            aloss = -q1(torch.cat([o, torch.tanh(actor(o))], 1)).mean()
            a_opt.zero_grad()
            aloss.backward()
            a_opt.step()
            with torch.no_grad():
                for net, tgt in ((actor, actor_t), (q1, q1_t), (q2, q2_t)):
                    for p, tp in zip(net.parameters(), tgt.parameters()):
                        tp.mul_(1 - cfg.tau).add_(p, alpha=cfg.tau)

    return step


def timed(step, start: int, n: int) -> float:  # noqa: ANN001
    t = time.perf_counter()
    for i in range(start, start + n):
        step(i)
    return n / (time.perf_counter() - t)


def bench_env(num_envs: int, steps: int) -> float:
    env = FormationVecEnv(EnvConfig(), [random_scenario(s) for s in range(num_envs)], list(range(num_envs)))
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.1, 0.1, (steps, num_envs, env.n_robots, 2))
    env.step(acts[0])
    t = time.perf_counter()
    for k in range(steps):
        env.step(acts[k])
    return steps * num_envs / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=2000)
    p.add_argument("--env-steps", type=int, default=300)
    args = p.parse_args()
    torch.set_num_threads(1)
    cfg = AlgoConfig()
    buf = ReplayBuffer(200_000)
    fill(buf, 200_000, np.random.default_rng(0))
    bare, lib = bare_stepper(cfg, buf), library_stepper(cfg, buf)
    timed(bare, 0, 50), timed(lib, 0, 50)  # warm-up
    # Short interleaved blocks, so that load from other processes hits both loops alike; the
    # median of the per-block ratios is the figure.
    block, rounds = 100, max(1, args.updates // 100)
    rb, rl = [], []
    for r in range(rounds):
        start = 50 + r * block
        rb.append(timed(bare, start, block))
        rl.append(timed(lib, start, block))
    ratio = float(np.median(np.array(rl) / np.array(rb)))
    b, lbest = float(np.median(rb)), float(np.median(rl))
    print(f"TD3 updates/s (batch {cfg.batch_size}, 2x{cfg.hidden[0]} nets, 1 thread, median of {rounds} blocks): "
          f"bare torch {b:.0f}, formctl {lbest:.0f}; formctl/bare = {ratio:.3f} "
          f"(overhead {100 * (1 / ratio - 1):.1f} %, target < 20 %)")
    for n in (1, 16, 64):
        print(f"environment transitions/s, {n:3d} envs x 12 robots (paper guidance + gate + Kabsch + reward + obs): "
              f"{bench_env(n, args.env_steps if n > 1 else 4 * args.env_steps):.0f}")


if __name__ == "__main__":
    main()
