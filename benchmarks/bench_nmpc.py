"""NMPC per-formation solve time: fatrop against IPOPT on the same body problems, in the same run.

Runs the NMPC guidance (fatrop, the default) in closed loop (no filter, no projection) on the
paper preset and a few random scenarios. Every body problem the controller solves is solved
again on the identical parameter vector by: fatrop cold (the reference-following initial guess),
IPOPT cold (same guess) and IPOPT warm (the controller's shifted primal and dual guess).
Body problems on which no constraint binds take the exact closed-form optimum (`BodyNmpc.solve_free`)
and no NLP; they are counted and timed apart. Prints the median and 99th percentile solve time of each, failures, and the largest difference
between the fatrop and IPOPT plans. ``--record FILE`` keeps some instances with constraints on which both agree
(parameters and both solutions) for the tests. Run it on one core::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_nmpc.py [--steps 150] [--random 2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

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
    ap.add_argument("--record", type=Path, help="save every 25th instance (p, fatrop and IPOPT u) to this .npz")
    args = ap.parse_args()

    guidance = NmpcGuidance()
    times: dict[str, list[float]] = {k: [] for k in ("fatrop warm", "fatrop cold", "ipopt cold", "ipopt warm")}
    cpu: dict[str, list[float]] = {k: [] for k in times}
    fails = dict.fromkeys(times, 0)
    diffs: list[float] = []
    costs: list[tuple[float, float]] = []
    rec: list[tuple] = []
    cfgs = [paper_scenario()] + [random_scenario(s) for s in range(args.random)]
    build = guidance.problem
    wrapped: set[int] = set()

    free = {"hit": [], "declined": 0}

    def problem(n_obs, n_oth, dt, solver=None):
        prob = build(n_obs, n_oth, dt, solver)
        if solver is None and id(prob) not in wrapped:
            wrapped.add(id(prob))
            prob.solve = timed(prob, prob.solve, build(n_obs, n_oth, dt, "ipopt"))
            prob.solve_free = counted(prob.solve_free)
        return prob

    def counted(solve_free):
        def run(p):
            t = time.perf_counter()
            sol = solve_free(p)
            if sol is None:
                free["declined"] += 1
            else:
                free["hit"].append(time.perf_counter() - t)
            return sol

        return run

    def timed(prob, solve, ref):
        def run(p, x0=None, lam_g=None):
            used = solve(p, x0, lam_g)
            runs = {"fatrop warm" if lam_g is not None else "fatrop cold": used}
            if lam_g is not None:
                runs["fatrop cold"] = solve(p)
                runs["ipopt warm"] = ref.solve(p, x0, lam_g)
            runs["ipopt cold"] = ref.solve(p)
            for k, r in runs.items():
                times[k].append(r["time"])
                cpu[k].append(r["cpu"])
                fails[k] += not r["success"]
            a, b = runs["fatrop cold"], runs["ipopt cold"]
            if a["success"] and b["success"]:
                diffs.append(float(np.abs(a["u"] - b["u"]).max()))
                costs.append((a["cost"], b["cost"]))
                if len(diffs) % 20 == 1 and prob.n_obs + prob.n_oth and diffs[-1] < 1e-3:
                    rec.append((prob.n_obs, prob.n_oth, p, a["u"], b["u"]))
            return used

        return run

    guidance.problem = problem
    t0 = time.perf_counter()
    for cfg in cfgs:
        simulate(build_world(cfg), Pipeline(guidance=guidance), horizon=args.steps, record=False)
    wall = time.perf_counter() - t0
    g = guidance.gains
    print(f"NMPC body problem (multiple shooting, H = {g.horizon}, L <= {g.max_obstacles} obstacles, "
          f"K <= {g.max_neighbours} neighbours, tol {g.tol:g}): {len(cfgs)} scenarios x {args.steps} steps, "
          f"{len(times['ipopt cold'])} body problems ({wall:.0f} s)")
    print(f"{'solver / start':<14} {'median ms':>10} {'p99 ms':>8} {'cpu median':>11} {'cpu p99':>8} {'failed':>7} "
          f"{'solves':>7}")
    for k, v in times.items():
        ms, cms = np.asarray(v) * 1e3, np.asarray(cpu[k]) * 1e3
        if len(ms):
            print(f"{k:<14} {np.median(ms):10.2f} {np.percentile(ms, 99):8.2f} {np.median(cms):11.2f} "
                  f"{np.percentile(cms, 99):8.2f} {fails[k]:7d} {len(ms):7d}")
    hit = np.asarray(free["hit"]) * 1e3
    if len(hit):
        print(f"{'closed form':<14} {np.median(hit):10.3f} {np.percentile(hit, 99):8.3f} {'':>11} {'':>8} {0:7d} "
              f"{len(hit):7d}")
    print(f"body problems where no constraint binds (exact closed-form optimum, no NLP): {len(hit)} of "
          f"{len(hit) + free['declined']} ({len(hit) / max(len(hit) + free['declined'], 1):.0%}); the NLP rows above "
          f"are the others, each solved by every solver / start")
    fw, iw = np.asarray(times["fatrop warm"]), np.asarray(times["ipopt warm"])
    ic = np.asarray(times["ipopt cold"])
    print(f"ipopt warm / fatrop warm: median {np.median(iw) / np.median(fw):.2f}x, "
          f"p99 {np.percentile(iw, 99) / np.percentile(fw, 99):.2f}x; ipopt cold / fatrop warm median "
          f"{np.median(ic) / np.median(fw):.2f}x (aim: fatrop warm median <= 5 ms, p99 <= 15 ms)")
    d = np.asarray(diffs)
    print(f"fatrop vs IPOPT plans (both cold, both converged, {len(d)} problems): max |du| = {d.max():.2e} m/s, "
          f"99th percentile {np.percentile(d, 99):.2e}; within 1e-3: {np.mean(d <= 1e-3):.1%}, "
          f"within 1e-2 (the solver tolerance's reach): {np.mean(d <= 1e-2):.1%}")
    f = np.asarray(costs)[d > 1e-2]
    if len(f):  # the body problem is nonconvex (circles): the rest are different local optima
        rel = (f[:, 0] - f[:, 1]) / np.maximum(np.abs(f[:, 1]), 1.0)  # costs near 0 are not scaled up
        print(f"  the {len(f)} others are different local optima: fatrop's cost lower in {np.mean(rel < 0):.0%}, "
              f"cost difference / max(|IPOPT cost|, 1): median {np.median(rel):+.2%}, "
              f"range [{rel.min():+.2%}, {rel.max():+.2%}]")
    if args.record:
        arrays = {f"{k}{i}": v for i, r in enumerate(rec) for k, v in zip(("p", "u_fatrop", "u_ipopt"), r[2:])}
        np.savez_compressed(args.record, sizes=np.array([r[:2] for r in rec]), horizon=g.horizon,
                            dt=float(build_world(cfgs[0]).dt), **arrays)
        print(f"recorded {len(rec)} instances to {args.record}")


if __name__ == "__main__":
    main()
