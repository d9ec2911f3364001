"""Robot-steps per second of a full batched rollout, against baselines measured in the same run.

A rollout step here is: the paper's guidance law, clip, unicycle dynamics, Kabsch projection
and every per-step metric (formation error, goal distance, collisions, violations, reward).
Measured, each the best of ``--repeat``:

* ``simulate`` on the fused path (`formctl.fused`, the default for this pipeline) and on the
  staged numpy reference (``Pipeline(fused=False)``), B = 1, 64, 1024;
* the same step in plain Python loops over environments and robots (the per-robot loop);
* the *compiled ceiling*: one numba kernel of the unicycle step under fixed controls, the Kabsch
  projection and the pair-collision count only (no guidance, no other metric, no Python per step);
* VMAS ``navigation`` with 12 agents on one torch thread, B = 1024, when ``vmas`` imports.

Usage::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_rollout.py [--steps 100]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from numba import njit

from formctl.generators import random_scenario
from formctl.guidance import PotentialFieldGuidance
from formctl.kabsch import KabschProjection
from formctl.pipeline import Pipeline
from formctl.simulator import simulate
from formctl.world import build_world


def loop_step(poses, world, b, gains):
    """One step of environment ``b`` in plain Python (the baseline)."""
    g = gains
    n = len(poses)
    group = world.formations.group.tolist()
    m_count = world.formations.n_formations
    cx = [0.0] * m_count
    cy = [0.0] * m_count
    cnt = [0] * m_count
    for i in range(n):
        cx[group[i]] += poses[i][0]
        cy[group[i]] += poses[i][1]
        cnt[group[i]] += 1
    cx = [cx[m] / cnt[m] for m in range(m_count)]
    cy = [cy[m] / cnt[m] for m in range(m_count)]
    goals = world.goals[b].tolist()
    obst = world.obstacles[b].tolist()
    new = []
    for i in range(n):
        m = group[i]
        dx, dy = goals[m][0] - cx[m], goals[m][1] - cy[m]
        d = math.hypot(dx, dy)
        s = g.cruise_speed * min(1.0, d / g.slow_radius) / max(d, 1e-9)
        vx, vy = dx * s, dy * s
        for ox, oy, r in obst:
            ex, ey = poses[i][0] - ox, poses[i][1] - oy
            dd = math.hypot(ex, ey)
            h = max(dd - r - world.d_safe, 0.05)
            if h < g.obstacle_influence:
                mag = g.k_obstacle * (1 / h - 1 / g.obstacle_influence) / h**2
                vx += mag * ex / dd
                vy += mag * ey / dd
        for j in range(n):
            if j != i:
                ex, ey = poses[i][0] - poses[j][0], poses[i][1] - poses[j][1]
                dd = math.hypot(ex, ey)
                if dd < g.separation_distance:
                    dc = max(dd, 0.05)
                    mag = g.k_separation * (1 / dc - 1 / g.separation_distance) / dc**2
                    vx += mag * ex / dc
                    vy += mag * ey / dc
        for k in range(m_count):
            if k != m:
                ex, ey = cx[m] - cx[k], cy[m] - cy[k]
                dd = math.hypot(ex, ey)
                reach = world.d_group + g.group_influence
                if dd < reach:
                    vx += g.k_group * (reach - dd) * ex / dd
                    vy += g.k_group * (reach - dd) * ey / dd
        sp = math.hypot(vx, vy)
        th = poses[i][2]
        err = math.remainder(math.atan2(vy, vx) - th, 2 * math.pi) if sp > 1e-9 else 0.0
        v = max(-world.v_max, min(world.v_max, sp * math.cos(err)))
        w = max(-world.omega_max, min(world.omega_max, g.k_heading * err))
        new.append([poses[i][0] + v * math.cos(th) * world.dt, poses[i][1] + v * math.sin(th) * world.dt,
                    math.remainder(th + w * world.dt, 2 * math.pi), v, w])
    # Kabsch projection per formation
    offs = world.formations.offsets.tolist()
    out = [p[:3] for p in new]
    err_total = 0.0
    for m in range(m_count):
        idx = [i for i in range(n) if group[i] == m]
        mx = sum(new[i][0] for i in idx) / len(idx)
        my = sum(new[i][1] for i in idx) / len(idx)
        cr = dt = 0.0
        for i in idx:
            qx, qy = new[i][0] - mx, new[i][1] - my
            cr += offs[i][0] * qy - offs[i][1] * qx
            dt += offs[i][0] * qx + offs[i][1] * qy
        a = math.atan2(cr, dt)
        ca, sa = math.cos(a), math.sin(a)
        for i in idx:
            sx = mx + ca * offs[i][0] - sa * offs[i][1]
            sy = my + sa * offs[i][0] + ca * offs[i][1]
            out[i][0] += 0.8 * (sx - out[i][0])
            out[i][1] += 0.8 * (sy - out[i][1])
            err_total += (out[i][0] - sx) ** 2 + (out[i][1] - sy) ** 2
    # every per-step metric the vectorised rollout computes
    pair = contacts = margin = 0
    for i in range(n):
        for j in range(i + 1, n):
            if math.hypot(out[i][0] - out[j][0], out[i][1] - out[j][1]) < world.d_min:
                pair += 1
        for ox, oy, r in obst:
            d = math.hypot(out[i][0] - ox, out[i][1] - oy)
            contacts += d < r + world.robot_radius
            margin += d < r + world.d_safe
    gx = [sum(out[i][0] for i in range(n) if group[i] == m) / cnt[m] for m in range(m_count)]
    gy = [sum(out[i][1] for i in range(n) if group[i] == m) / cnt[m] for m in range(m_count)]
    group_viol = sum(
        math.hypot(gx[a] - gx[c], gy[a] - gy[c]) < world.d_group for a in range(m_count) for c in range(a + 1, m_count)
    )
    goal_d = [math.hypot(gx[m] - goals[m][0], gy[m] - goals[m][1]) for m in range(m_count)]
    effort = sum(p[3] ** 2 + p[4] ** 2 for p in new)
    reward = -(10.0 * err_total / n + 0.1 * sum(goal_d) + pair + margin + 0.01 * effort)
    done = all(d <= world.goal_radius for d in goal_d)
    return out, reward, (pair + contacts, margin + group_viol, done)


def bench_loop(world, steps: int) -> float:
    gains = PotentialFieldGuidance().gains
    n = world.n_robots
    t0 = time.perf_counter()
    for b in range(world.batch):
        poses = world.start[b].tolist()
        for _ in range(steps):
            poses, _, _ = loop_step(poses, world, b, gains)
    return world.batch * n * steps / (time.perf_counter() - t0)


def bench_vectorised(world, steps: int, repeats: int = 3, fused: bool = True) -> float:
    pipe = Pipeline(PotentialFieldGuidance(), projection=KabschProjection(0.8), fused=fused)
    simulate(world, pipe, horizon=2, record=False)  # compile outside the timing
    best = 0.0
    for _ in range(repeats):
        # far goals so no environment finishes early: every step costs the full batch
        t0 = time.perf_counter()
        simulate(world, pipe, horizon=steps, record=False)
        best = max(best, world.batch * world.n_robots * steps / (time.perf_counter() - t0))
    return best


@njit(cache=True)
def _ceiling(x, y, th, v, w, dt, rx, ry, starts, counts, alpha, d_min, steps):  # pragma: no cover - compiled
    nb, n = x.shape
    hits = 0
    sx, sy = np.empty(n), np.empty(n)
    for _ in range(steps):
        for b in range(nb):
            for i in range(n):
                x[b, i] += v[b, i] * np.cos(th[b, i]) * dt
                y[b, i] += v[b, i] * np.sin(th[b, i]) * dt
                th[b, i] += w[b, i] * dt
            for m in range(starts.shape[0]):
                s0, s1 = starts[m], starts[m] + counts[m]
                mx, my = 0.0, 0.0
                for i in range(s0, s1):
                    mx += x[b, i]
                    my += y[b, i]
                mx /= counts[m]
                my /= counts[m]
                cr, dd = 0.0, 0.0
                for i in range(s0, s1):
                    cr += rx[i] * (y[b, i] - my) - ry[i] * (x[b, i] - mx)
                    dd += rx[i] * (x[b, i] - mx) + ry[i] * (y[b, i] - my)
                a = np.arctan2(cr, dd)
                ca, sa = np.cos(a), np.sin(a)
                for i in range(s0, s1):
                    sx[i] = ca * rx[i] - sa * ry[i] + mx
                    sy[i] = sa * rx[i] + ca * ry[i] + my
                    x[b, i] += alpha * (sx[i] - x[b, i])
                    y[b, i] += alpha * (sy[i] - y[b, i])
            for i in range(n):
                for j in range(i + 1, n):
                    ex, ey = x[b, i] - x[b, j], y[b, i] - y[b, j]
                    if ex * ex + ey * ey < d_min * d_min:
                        hits += 1
    return hits


def bench_ceiling(world, steps: int, repeats: int = 3) -> float:
    """Robot-steps/s of the compiled ceiling kernel (dynamics under fixed controls + Kabsch + collisions)."""
    fs = world.formations
    rng = np.random.default_rng(0)
    args = (rng.uniform(0.2, 1.0, world.start.shape[:2]), rng.uniform(-0.5, 0.5, world.start.shape[:2]),
            float(world.dt), np.ascontiguousarray(fs.offsets[:, 0]), np.ascontiguousarray(fs.offsets[:, 1]),
            fs.starts.astype(np.int64), fs.counts.astype(np.int64), 0.8, float(world.d_min))
    start = [np.ascontiguousarray(world.start[..., k]) for k in range(3)]
    _ceiling(*[a.copy() for a in start], *args, 1)
    best = 0.0
    for _ in range(repeats):
        x, y, th = (a.copy() for a in start)
        t0 = time.perf_counter()
        _ceiling(x, y, th, *args, steps)
        best = max(best, world.batch * world.n_robots * steps / (time.perf_counter() - t0))
    return best


def bench_vmas(batch: int, steps: int, repeats: int = 3) -> float | None:
    """Robot-steps/s of VMAS navigation with 12 agents on one torch thread (None without vmas)."""
    try:
        import torch
        import vmas
    except ImportError:
        return None
    torch.set_num_threads(1)
    env = vmas.make_env("navigation", num_envs=batch, device="cpu", n_agents=12, continuous_actions=True, seed=0)
    actions = [torch.zeros(batch, 2) + 0.1 for _ in range(env.n_agents)]
    env.step(actions)
    best = 0.0
    for _ in range(repeats):
        env.reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(actions)
        best = max(best, batch * env.n_agents * steps / (time.perf_counter() - t0))
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    cfgs = [random_scenario(s) for s in range(1024)]
    loop_rate = bench_loop(build_world(cfgs[:4]), args.steps)
    print(f"python loop (4 envs):        {loop_rate / 1e3:9.1f} k robot-steps/s")
    rates = {}
    for b in (1, 64, 1024):
        world = build_world(cfgs[:b])
        fused = bench_vectorised(world, args.steps, args.repeat)
        staged = bench_vectorised(world, args.steps, args.repeat, fused=False)
        rates[b] = fused
        print(f"batch {b:5d}: fused {fused / 1e6:7.3f} M robot-steps/s, staged numpy {staged / 1e6:7.3f} M "
              f"(fused/staged {fused / staged:5.2f}x)   fused vs loop {fused / loop_rate:8.1f}x")
    world = build_world(cfgs)
    ceiling = bench_ceiling(world, args.steps, args.repeat)
    print(f"compiled ceiling (dynamics + Kabsch + collisions), B = 1024: {ceiling / 1e6:7.3f} M robot-steps/s; "
          f"fused rollout = {rates[1024] / ceiling:.2f} of it")
    vm = bench_vmas(1024, max(10, args.steps // 5), args.repeat)
    if vm is None:
        print("VMAS: not installed (pip install vmas)")
    else:
        print(f"VMAS navigation-12, 1 thread, B = 1024: {vm / 1e6:7.3f} M robot-steps/s; fused rollout "
              f"{rates[1024] / vm:6.1f}x VMAS")


if __name__ == "__main__":
    main()
