"""TD3 update throughput against plain-PyTorch TD3 updates, and environment transitions per second.

Four update loops train the same architecture (actor and twin critics, batch 256) on the same
replay buffer, in the same process:

* ``formctl``: `formctl.rl.td3.update` fed by `ReplayBuffer.sample`;
* ``cleanrl``: the CleanRL ``td3_continuous_action.py`` update written inline (``F.mse_loss``
  on each critic, default Adam for the actor and for the two critics, targets soft-updated by
  a Python loop ``tp.data.copy_(tau * p.data + (1 - tau) * tp.data)`` over the parameters);
* ``foreach``: the same update with ``Adam(foreach=True)`` and the targets updated by one
  ``torch._foreach_mul_`` / ``torch._foreach_add_`` pair over all target parameters;
* ``fused``: ``Adam(fused=True)`` and one ``torch._foreach_lerp_`` over all target parameters.

Each loop runs blocks of 50 updates (``--block``), interleaved round by round (the order rotates each
round), so that load from other processes hits every loop alike; the figures are the medians
over the rounds, and the ratio is the median per-round ratio of formctl to the plain variant
with the best median. Everything runs on 1 thread. The ratio is measured in this run, so it
does not depend on the machine.

Run: ``OMP_NUM_THREADS=1 taskset -c 1 python benchmarks/bench_td3.py [--updates 1500] [--hidden 256 128]``
"""

from __future__ import annotations

import argparse
import copy
import time
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from formctl.generators import random_scenario
from formctl.rl.env import EnvConfig, FormationVecEnv
from formctl.rl.td3 import Agent, AlgoConfig, ReplayBuffer, update

Step = Callable[[int], None]
PLAIN = ("cleanrl", "foreach", "fused")


def fill(buf: ReplayBuffer, n: int, rng: np.random.Generator) -> None:
    """Fill ``buf`` with ``n`` random transitions."""
    buf.add(rng.normal(size=(n, 18)).astype(np.float32), rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(size=(n, 18)).astype(np.float32),
            (rng.random(n) < 0.01).astype(np.float32))


def library_stepper(cfg: AlgoConfig, buf: ReplayBuffer) -> Step:
    """``formctl.rl.td3.update`` on minibatches from ``ReplayBuffer.sample``."""
    torch.manual_seed(0)
    agent = Agent(cfg)
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)

    def step(i: int) -> None:
        update(agent, buf.sample(cfg.batch_size, rng), gen)

    return step


def plain_mlp(n_in: int, hidden: tuple[int, ...], n_out: int) -> torch.nn.Sequential:
    """``Linear, ReLU, ..., Linear`` as CleanRL writes it."""
    sizes = [n_in, *hidden, n_out]
    layers: list[torch.nn.Module] = []
    for i in range(len(sizes) - 1):
        layers += [torch.nn.Linear(sizes[i], sizes[i + 1]), torch.nn.ReLU()]
    return torch.nn.Sequential(*layers[:-1])


def plain_stepper(cfg: AlgoConfig, buf: ReplayBuffer, variant: str) -> Step:
    """A plain-PyTorch TD3 update over the same architecture: ``cleanrl``, ``foreach`` or ``fused``."""
    torch.manual_seed(0)
    ref = Agent(cfg)  # only for the initial weights; everything below is plain torch
    actor, q1, q2 = plain_mlp(18, cfg.hidden, 2), plain_mlp(20, cfg.hidden, 1), plain_mlp(20, cfg.hidden, 1)
    for net, src in ((actor, ref.actor.net), (q1, ref.critics.qs[0]), (q2, ref.critics.qs[1])):
        net.load_state_dict(src.state_dict())
    actor_t, q1_t, q2_t = copy.deepcopy(actor), copy.deepcopy(q1), copy.deepcopy(q2)
    opt_kw = {"cleanrl": {}, "foreach": {"foreach": True}, "fused": {"fused": True}}[variant]
    a_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr, **opt_kw)
    q_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=cfg.critic_lr, **opt_kw)
    nets, tgts = (actor, q1, q2), (actor_t, q1_t, q2_t)
    src = [p for net in nets for p in net.parameters()]
    dst = [p for net in tgts for p in net.parameters()]
    scale, tau = ref.actor.obs_scale, cfg.tau
    rng = np.random.default_rng(0)
    size = len(buf)

    def soft_update() -> None:
        with torch.no_grad():
            if variant == "cleanrl":
                for net, tgt in zip(nets, tgts):
                    for p, tp in zip(net.parameters(), tgt.parameters()):
                        tp.data.copy_(tau * p.data + (1 - tau) * tp.data)
            elif variant == "foreach":
                torch._foreach_mul_(dst, 1.0 - tau)
                torch._foreach_add_(dst, src, alpha=tau)
            else:
                torch._foreach_lerp_(dst, src, tau)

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
            soft_update()

    return step


def timed(step: Step, start: int, n: int) -> float:
    """Updates per second over ``n`` calls of ``step``."""
    t = time.perf_counter()
    for i in range(start, start + n):
        step(i)
    return n / (time.perf_counter() - t)


def bench_updates(cfg: AlgoConfig, buf: ReplayBuffer, updates: int, block: int = 100) -> dict[str, np.ndarray]:
    """Per-round updates/s of every loop (interleaved blocks of ``block`` updates, rotating order)."""
    steppers = {"formctl": library_stepper(cfg, buf), **{v: plain_stepper(cfg, buf, v) for v in PLAIN}}
    names = list(steppers)
    for s in steppers.values():
        timed(s, 0, 50)  # warm-up
    rounds = max(1, updates // block)
    rates: dict[str, list[float]] = {k: [] for k in names}
    for r in range(rounds):
        start = 50 + r * block
        for k in names[r % len(names):] + names[: r % len(names)]:
            rates[k].append(timed(steppers[k], start, block))
    return {k: np.array(v) for k, v in rates.items()}


def bench_env(num_envs: int, steps: int) -> float:
    """Environment transitions per second (12 robots per environment)."""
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
    p.add_argument("--updates", type=int, default=1500, help="updates per loop and network size (default 1500)")
    p.add_argument("--block", type=int, default=50, help="updates per timed block (default 50)")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 128], help="hidden widths to run (2 layers each)")
    p.add_argument("--env-steps", type=int, default=300, help="environment steps (0: skip the environment rows)")
    args = p.parse_args()
    torch.set_num_threads(1)
    buf = ReplayBuffer(200_000)
    fill(buf, 200_000, np.random.default_rng(0))
    for width in args.hidden:
        cfg = AlgoConfig(hidden=(width, width))
        rates = bench_updates(cfg, buf, args.updates, args.block)
        med = {k: float(np.median(v)) for k, v in rates.items()}
        best = max(PLAIN, key=med.__getitem__)
        ratio = float(np.median(rates["formctl"] / rates[best]))
        print(f"TD3 updates/s (batch {cfg.batch_size}, 2x{width} nets, 1 thread, median of {len(rates[best])} "
              f"blocks of {args.block}): " + ", ".join(f"{k} {v:.0f}" for k, v in med.items())
              + f"; formctl/best plain ({best}) = {ratio:.3f} (target >= 0.95); formctl/each: "
              + ", ".join(f"{k} {np.median(rates['formctl'] / rates[k]):.3f}" for k in PLAIN))
    if args.env_steps > 0:
        for n in (1, 16, 64):
            print(f"environment transitions/s, {n:3d} envs x 12 robots (paper guidance + gate + Kabsch + reward + obs): "
                  f"{bench_env(n, args.env_steps if n > 1 else 4 * args.env_steps):.0f}")


if __name__ == "__main__":
    main()
