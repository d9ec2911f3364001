"""NMPC per-formation solve time: warm start against cold start, measured in the same run.

Runs the NMPC guidance in closed loop (no filter, no projection) on the paper preset and a
few random scenarios. Every solve is done twice on the identical parameter vector: cold
(zero initial guess, no multipliers) and warm (shifted previous primal and dual solution,
the one the controller uses). Prints the median and 99th percentile of each and their ratio.
Run it on one core::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_nmpc.py [--steps 150] [--random 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from formctl.generators import paper_scenario, random_scenario
from formctl.guidance.nmpc import NmpcGuidance
from formctl.pipeline import Pipeline
from formctl.simulator import simulate
from formctl.world import build_world


def main() -> None:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150, help="closed-loop steps per scenario")
    ap.add_argument("--random", type=int, default=2, help="random scenarios besides the paper preset")
    args = ap.parse_args()

    guidance = NmpcGuidance()
    warm_t: list[float] = []
    cold_t: list[float] = []
    cold_fail = warm_fail = 0
    cfgs = [paper_scenario()] + [random_scenario(s) for s in range(args.random)]
    t0 = time.perf_counter()
    for cfg in cfgs:
        world = build_world(cfg)
        prob = guidance.problem(world)
        solve = prob.solve

        def timed(p, x0=None, lam_x=None, lam_g=None, _solve=solve):
            nonlocal cold_fail, warm_fail
            cold = _solve(p)
            cold_t.append(cold["time"])
            cold_fail += not cold["success"]
            if x0 is None:
                return cold
            warm = _solve(p, x0, lam_x, lam_g)
            warm_t.append(warm["time"])
            warm_fail += not warm["success"]
            return warm

        prob.solve = timed
        try:
            simulate(world, Pipeline(guidance=guidance), horizon=args.steps, record=False)
        finally:
            prob.solve = solve
    wall = time.perf_counter() - t0
    w, c = np.asarray(warm_t) * 1e3, np.asarray(cold_t) * 1e3
    print(f"NMPC body problem: horizon {guidance.gains.horizon}, {len(cfgs)} scenarios x {args.steps} steps, "
          f"{len(c)} solves ({wall:.0f} s)")
    print(f"{'start':<6} {'median ms':>10} {'p99 ms':>8} {'failed':>7}")
    print(f"{'cold':<6} {np.median(c):10.2f} {np.percentile(c, 99):8.2f} {cold_fail:7d}")
    print(f"{'warm':<6} {np.median(w):10.2f} {np.percentile(w, 99):8.2f} {warm_fail:7d}")
    print(f"cold / warm median ratio: {np.median(c) / np.median(w):.2f}x; "
          f"p99 ratio {np.percentile(c, 99) / np.percentile(w, 99):.2f}x (aim: warm median < 20 ms per formation)")


if __name__ == "__main__":
    main()
