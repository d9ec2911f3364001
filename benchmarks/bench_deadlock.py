"""Deadlock resolution at scale: `grid_crossing(seed, M)` with the virtual structure, the central
filter and the safe-state projection, one episode per seed.

Prints, per seed: success, steps, formations home at the end, the largest centroid-to-goal
distance left, contacts (collisions), safety violations, filter fallbacks/unsolved and wall time.
``--no-resolve`` runs the law without deadlock resolution (``deadlock_window = 0``), the baseline::

    python benchmarks/bench_deadlock.py --seeds 0 1 2 3 4 [--no-resolve] [--horizon 1500]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from formctl.builder import PipelineSpec, build_pipeline
from formctl.families import grid_crossing
from formctl.metrics import goal_distances
from formctl.simulator import simulate
from formctl.world import build_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--formations", type=int, default=48)
    ap.add_argument("--horizon", type=int, default=1500)
    ap.add_argument("--density", type=float, default=0.5, help="obstacle_density of grid_crossing")
    ap.add_argument("--noise", action="store_true", help="the paper's Gaussian disturbance")
    ap.add_argument("--no-resolve", action="store_true")
    ap.add_argument("--save", default=None, help="write each seed's centroid track to SAVE_seed<k>.npz")
    args = ap.parse_args()
    for seed in args.seeds:
        world = build_world([grid_crossing(seed, args.formations, obstacle_density=args.density)])
        pipe = build_pipeline(PipelineSpec(guidance="virtual", filter="central", projection="safe-state",
                                           noise=args.noise))
        if args.no_resolve and hasattr(pipe.guidance.gains, "deadlock_window"):
            gains = dataclasses.replace(pipe.guidance.gains, deadlock_window=0)
            pipe = dataclasses.replace(pipe, guidance=dataclasses.replace(pipe.guidance, gains=gains))
        t = time.perf_counter()
        roll = simulate(world, pipe, horizon=args.horizon, rng=np.random.default_rng(seed))
        wall = time.perf_counter() - t
        if args.save:
            tr = roll.poses[0, : int(roll.steps[0]) + 1]
            cen = np.stack([goal_distances(p[None, :, :2], world.formations, world.goals)[0] for p in tr])
            np.savez_compressed(f"{args.save}_seed{seed}.npz", goal_dist=cen, poses=tr[::5], goals=world.goals[0])
        last = roll.poses[0, int(roll.steps[0])][None]
        gd = goal_distances(last[..., :2], world.formations, world.goals)[0]
        home = int((gd <= world.goal_radius).sum())
        print(f"seed {seed}: M={args.formations} N={world.n_robots if hasattr(world, 'n_robots') else last.shape[1]} "
              f"success={bool(roll.success[0])} steps={int(roll.steps[0])} home={home}/{len(gd)} "
              f"worst_goal_dist={gd.max():.2f} m contacts={int(roll.collisions[0])} "
              f"violations={int(roll.safety_violations[0])} fallbacks={int(roll.filter_fallbacks[0])} "
              f"unsolved={int(roll.filter_unsolved[0])} wall={wall:.1f} s horizon={args.horizon} "
              f"(world.horizon={world.horizon})", flush=True)


if __name__ == "__main__":
    main()
