"""Scaling with the robot count: central filter per step and virtual-structure reset, with baselines.

Worlds: `formctl.families.grid_crossing` (seed 0) with M = 3, 12, 24, 48, 96 formations, i.e.
N = 12, 48, 96, 192, 384 robots at constant density. For each, one closed-loop episode with the
virtual structure, the central filter and the safe-state projection gives the filter's inputs
of every step; on those inputs, in the same run, it times

* the filter as shipped (``block_above = 32``: one QP per environment below 32 robots, the
  block-sparse QP from 32 on), and
* the dense baseline (``block_above`` = infinity: every row of every pair, one QP), on at most
  ``--dense-steps`` of the steps,

each call the fastest of ``--repeat``, and prints the median and mean per step, the ratio, and the
fitted exponent of the shipped filter's mean time in N. It also runs the whole episode with each
filter (success, contacts) and times the planner's reset, culled against dense (``plan_paths(...,
dense=True)``), for the ``--reset`` formation counts with one obstacle on every quad corner, and
(``--rollout B``, default 1024) `filtered_rollout`: the paper law's rollout with the central filter and
the safe-state projection, staged and fused, against the unfiltered one in the same run.
``--plot PATH`` writes the curves as a PNG. Run it alone on one core::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_scale.py [--plot docs/scale.png]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from formctl.builder import PipelineSpec, build_pipeline
from formctl.families import grid_crossing
from formctl.guidance.paths import plan_paths
from formctl.kabsch import kabsch_align
from formctl.safety.cbf_qp import make_central_filter
from formctl.simulator import simulate
from formctl.world import build_world

DENSE = 10**9


def episode(world, block_above: int, record: bool):
    """One episode with the virtual structure, the central filter and the safe-state projection."""
    pipe = build_pipeline(PipelineSpec(guidance="virtual", filter="central", projection="safe-state"))
    pipe.safety_filter.block_above = block_above
    t = time.perf_counter()
    roll = simulate(world, pipe, record=record, record_stages=record)
    return roll, time.perf_counter() - t


def time_calls(filt, world, poses, props, repeat: int) -> np.ndarray:
    """Fastest of ``repeat`` calls per step, seconds."""
    out = np.full(len(poses), np.inf)
    for _ in range(repeat):
        filt.reset()
        for k in range(len(poses)):
            t = time.perf_counter()
            filt.filter(poses[k], props[k], world)
            out[k] = min(out[k], time.perf_counter() - t)
    return out


def reset_times(counts, repeat: int) -> list[tuple[int, int, int, float, float]]:
    rows = []
    for m in counts:
        world = build_world([grid_crossing(0, m, obstacle_density=1.0)])
        start = kabsch_align(world.start, world.formations).centroid
        best = []
        for dense in (False, True):
            ts = []
            for _ in range(repeat if not dense or m <= 48 else 1):
                t = time.perf_counter()
                plan_paths(world, start, dense=dense)
                ts.append(time.perf_counter() - t)
            best.append(min(ts))
        rows.append((m, world.n_robots, world.obstacles.shape[1], best[0], best[1]))
        print(f"reset  M={m:3d} N={world.n_robots:4d} L={world.obstacles.shape[1]:3d}  culled {best[0]:8.3f} s  "
              f"dense {best[1]:8.3f} s  dense/culled {best[1] / best[0]:6.1f}x", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formations", type=int, nargs="+", default=[3, 12, 24, 48, 96])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dense-steps", type=int, default=40)
    ap.add_argument("--reset", type=int, nargs="*", default=[12, 24, 48, 96])
    ap.add_argument("--rollout", type=int, default=1024, help="batch of the filtered-rollout comparison (0: skip)")
    ap.add_argument("--plot", default=None)
    args = ap.parse_args()
    make_central_filter()  # compile the kernels before timing
    rows = []
    for m in args.formations:
        world = build_world([grid_crossing(0, m)])
        n = world.n_robots
        roll, wall = episode(world, 32, record=True)
        steps = int(roll.steps[0])
        poses = [roll.poses[:, k] for k in range(steps)]
        props = [roll.stages["u_proposed"][:, k] for k in range(steps)]
        new = time_calls(make_central_filter(), world, poses, props, args.repeat)
        sub = np.linspace(0, steps - 1, min(steps, args.dense_steps)).astype(int)
        dense = time_calls(make_central_filter(block_above=DENSE), world, [poses[k] for k in sub],
                           [props[k] for k in sub], 1)
        roll_d, wall_d = episode(world, DENSE, record=False)
        rows.append((n, np.median(new), new.mean(), np.median(dense), dense.mean(), new[sub].mean()))
        print(f"filter N={n:4d} steps={steps:3d}  shipped median {np.median(new) * 1e3:7.3f} ms mean "
              f"{new.mean() * 1e3:7.3f} ms | dense median {np.median(dense) * 1e3:8.3f} ms mean {dense.mean() * 1e3:8.3f} ms"
              f" | dense/shipped (same steps) {dense.mean() / new[sub].mean():6.1f}x", flush=True)
        print(f"       episode shipped: success {bool(roll.success[0])} contacts {int(roll.collisions[0])} "
              f"violations {int(roll.safety_violations[0])} fallbacks {int(roll.filter_fallbacks[0])} "
              f"steps {steps} wall {wall:.2f} s | dense: success {bool(roll_d.success[0])} contacts "
              f"{int(roll_d.collisions[0])} steps {int(roll_d.steps[0])} wall {wall_d:.2f} s", flush=True)
    ns = np.array([r[0] for r in rows], float)
    mean = np.array([r[2] for r in rows])
    if len(ns) > 1:
        slope = np.polyfit(np.log(ns), np.log(mean), 1)[0]
        slope_d = np.polyfit(np.log(ns), np.log([r[4] for r in rows]), 1)[0]
        print(f"fitted exponent of the mean filter time in N: shipped {slope:.2f}, dense {slope_d:.2f}")
    resets = reset_times(args.reset, args.repeat) if args.reset else []
    if args.rollout:
        filtered_rollout(args.rollout, args.repeat)
    if args.plot:
        plot(rows, resets, args.plot)


def filtered_rollout(batch: int, repeat: int, steps: int = 50) -> dict[str, float]:
    """Paper guidance at ``batch`` random worlds, same run: unfiltered (Kabsch state projection) on the
    fused path and on the staged numpy path, against the central filter + safe-state projection with
    DAQP (the default backend) and with ``solver="batched"``, each on the staged path and on the fused
    one (`formctl.fused`: compiled guidance and advance passes, the filter between them); and the safe
    fraction compiled vs numpy. Returns the best time of each case, seconds."""
    from formctl.generators import random_scenario
    from formctl.safety.barriers import BarrierParams
    from formctl.safety.projection import safe_step_fraction

    world = build_world([random_scenario(s % 64) for s in range(batch)])
    filt = dict(filter="central", projection="safe-state")
    cases = {"unfiltered fused": (PipelineSpec(), True), "unfiltered staged": (PipelineSpec(), False),
             "filtered daqp staged": (PipelineSpec(**filt), False),
             "filtered daqp fused": (PipelineSpec(**filt), True),
             "filtered batched staged": (PipelineSpec(**filt, solver="batched"), False),
             "filtered batched fused": (PipelineSpec(**filt, solver="batched"), True)}
    pipes = {}
    for name, (spec, fused) in cases.items():
        pipes[name] = build_pipeline(spec)
        pipes[name].fused = fused
        simulate(world, pipes[name], horizon=2, record=False)
    best = dict.fromkeys(cases, np.inf)
    for _ in range(repeat):  # interleaved, so that a burst of load on the machine hits every case alike
        for name, pipe in pipes.items():
            t = time.perf_counter()
            simulate(world, pipe, horizon=steps, record=False)
            best[name] = min(best[name], time.perf_counter() - t)
    for name, sec in best.items():
        print(f"rollout B={batch} {name:23s} {sec:.3f} s for {steps} steps "
              f"({batch * world.n_robots * steps / sec / 1e6:.2f} M robot-steps/s)", flush=True)
    for f in ("filtered daqp staged", "filtered daqp fused", "filtered batched staged", "filtered batched fused"):
        print(f"{f:23s} / unfiltered staged: {best[f] / best['unfiltered staged']:5.2f}x; "
              f"/ unfiltered fused: {best[f] / best['unfiltered fused']:5.2f}x")
    rng = np.random.default_rng(0)
    poses = world.start.copy()
    poses[..., :2] += rng.normal(0.0, 0.3, poses.shape[:2] + (2,))
    step = rng.normal(0.0, 0.2, poses.shape[:2] + (2,))
    tc = []
    for compiled in (True, False):
        ts = []
        for _ in range(repeat * 3):
            t = time.perf_counter()
            safe_step_fraction(poses, step, world, BarrierParams(), compiled=compiled)
            ts.append(time.perf_counter() - t)
        tc.append(min(ts))
    print(f"safe_step_fraction B={batch}: compiled {tc[0] * 1e3:.2f} ms, numpy reference {tc[1] * 1e3:.2f} ms, "
          f"ratio {tc[1] / tc[0]:.1f}x")
    return best


def plot(rows, resets, path: str) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ns = np.array([r[0] for r in rows], float)
    ax[0].loglog(ns, [r[2] * 1e3 for r in rows], "o-", label="shipped (block QP from N = 32), mean")
    ax[0].loglog(ns, [r[1] * 1e3 for r in rows], "o:", label="shipped, median")
    ax[0].loglog(ns, [r[4] * 1e3 for r in rows], "s-", label="dense baseline, mean")
    ax[0].loglog(ns, rows[0][2] * 1e3 * (ns / ns[0]) ** 1.2, "k--", lw=0.8, label="N^1.2 from N = 12")
    ax[0].axhline(2.0, color="r", lw=0.8, ls=":", label="2 ms")
    ax[0].set_xticks(ns)
    ax[0].set_xlabel("robots N (constant density)")
    ax[0].set_ylabel("central filter per step, ms")
    ax[0].legend(fontsize=7)
    if resets:
        nr = [r[1] for r in resets]
        ax[1].loglog(nr, [r[3] for r in resets], "o-", label="culled + shared planner")
        ax[1].loglog(nr, [r[4] for r in resets], "s-", label="dense planner")
        ax[1].axhline(1.0, color="r", lw=0.8, ls=":", label="1 s")
        ax[1].set_xticks(nr)
        ax[1].set_xlabel("robots N (grid-crossing, obstacle on every quad corner)")
        ax[1].set_ylabel("virtual-structure reset, s")
        ax[1].legend(fontsize=7)
    for a in ax:
        a.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        a.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
