"""Guidance laws on random scenarios and multi-formation layouts, filter central + safe-state projection.

For every (family, law, condition): success %, mean time to goal, collisions per episode and the
wall and CPU (process) time per episode (CPU time is what to compare on a shared machine), all
episodes run through `formctl.evaluation.evaluate` on the same scenarios and disturbance seeds.
Families: ``random`` (`random_scenario(seed)`), the library's scenario families
(`formctl.families.FAMILIES`: ``grid-crossing``, ``ring``, ``gap``, ... at their default sizes;
``all`` for every one) and the fixed layouts of `benchmarks/layouts.py` (``ring6``, ``grid16``, ...). Run::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_layouts.py --family ring8 --episodes 5 \
        --laws virtual,nmpc [--conditions nominal,disturbed] [--seed 10000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from layouts import LAYOUTS  # noqa: E402

from formctl.builder import PipelineSpec, build_pipeline  # noqa: E402
from formctl.evaluation import evaluate  # noqa: E402
from formctl.families import FAMILIES, make_family  # noqa: E402
from formctl.generators import random_scenario  # noqa: E402


def main() -> None:
    """Run the families and print one row per (family, law, condition)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="random", help="comma list: random, " + ", ".join(LAYOUTS))
    ap.add_argument("--laws", default="virtual,nmpc", help="comma list of guidance laws")
    ap.add_argument("--conditions", default="nominal", help="comma list of nominal, disturbed")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=10000, help="seed of episode 0")
    ap.add_argument("--batch", type=int, default=50, help="environments simulated at once")
    ap.add_argument("--json", type=Path, help="append the rows to this JSON-lines file")
    args = ap.parse_args()
    print(f"{'family':<8} {'law':<8} {'cond':<9} {'ep':>3} {'success %':>9} {'ttg s':>6} {'coll/ep':>7} "
          f"{'wall s/ep':>9} {'cpu s/ep':>8}", flush=True)
    names = [f for part in args.family.split(",") for f in (FAMILIES if part == "all" else [part])]
    for fam in names:
        if fam == "random":
            make = random_scenario
        elif fam in FAMILIES:
            make = lambda s, fam=fam: make_family(fam, s)  # noqa: E731
        else:
            make = LAYOUTS[fam]
        seeds = list(range(args.seed, args.seed + args.episodes))
        cfgs = [make(s) for s in seeds]
        for law in args.laws.split(","):
            for cond in args.conditions.split(","):
                pipe = build_pipeline(PipelineSpec(guidance=law, filter="central", projection="safe-state",
                                                   noise=cond == "disturbed"))
                t0, c0 = time.perf_counter(), time.process_time()
                res = evaluate(cfgs, pipe, seeds, None, batch=args.batch, progress=False)
                wall = (time.perf_counter() - t0) / len(seeds)
                cpu = (time.process_time() - c0) / len(seeds)
                eps = res["episodes"]
                succ = 100 * np.mean([e["success"] for e in eps])
                ttg = [e["time_to_goal"] for e in eps if e.get("time_to_goal") is not None]
                coll = np.mean([e["collisions"] for e in eps])
                row = {"family": fam, "law": law, "condition": cond, "episodes": len(eps), "success": succ,
                       "time_to_goal": float(np.mean(ttg)) if ttg else None, "collisions": float(coll),
                       "wall_per_episode": wall, "cpu_per_episode": cpu, "batch": args.batch,
                       "failed_seeds": [e["seed"] for e in eps if not e["success"]]}
                ttg_s = f"{row['time_to_goal']:6.1f}" if ttg else "     -"
                print(f"{fam:<8} {law:<8} {cond:<9} {len(eps):3d} {succ:9.1f} {ttg_s} {coll:7.2f} {wall:9.2f} {cpu:8.2f}"
                      + (f"  failed {row['failed_seeds']}" if row["failed_seeds"] else ""), flush=True)
                if args.json:
                    with args.json.open("a") as fh:
                        fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
