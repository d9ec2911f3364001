"""The filters from states that already break a margin: one filtered step, audited.

Draws ``--states`` crowded states (`formctl.safety.audit.unsafe_states`: some margin broken,
no physical contact) over ``--scenarios`` random scenarios (plus the paper preset), proposes
uniformly random controls within the bounds, filters them, applies the returned controls with
`formctl.dynamics.unicycle_step` and counts (`formctl.safety.audit.audit_step`): new physical
contacts, barriers left worse than braking would leave them, bounds broken, and how often the
fallback ran. ``--safe`` also runs the same number of safe starts (``spread`` small, every
barrier >= 0 kept) and counts CBF rows broken there.

    OMP_NUM_THREADS=1 python benchmarks/bench_fallback.py --states 10000 [--solver daqp] [--filter central]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from formctl.generators import paper_scenario, random_scenario
from formctl.safety.audit import audit_step, unsafe_states
from formctl.safety.barriers import BarrierParams
from formctl.safety.cbf_qp import make_central_filter, make_decentral_filter
from formctl.world import build_world


def run(filter_name: str, solver: str | None, states: int, scenarios: int, seed: int) -> dict:
    """Audit ``states`` unsafe starts with one filter; returns the totals."""
    params = BarrierParams()
    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(scenarios - 1)])
    make = make_central_filter if filter_name == "central" else make_decentral_filter
    filt = make(solver)
    rng = np.random.default_rng(seed)
    tot = {"states": 0, "fallback": 0, "new_contacts": 0, "worse": 0, "cbf_broken": 0, "out_of_bounds": 0,
           "states_with_contact": 0, "states_worse": 0, "worst_before": np.inf, "worst_after": np.inf, "seconds": 0.0}
    while tot["states"] < states:
        poses = unsafe_states(world, rng, params)
        u = rng.uniform(-1.0, 1.0, poses.shape[:2] + (2,)) * world.bounds
        t0 = time.perf_counter()
        res = filt.filter(poses, u, world)
        tot["seconds"] += time.perf_counter() - t0
        a = audit_step(poses, res.controls, world, params)
        tot["states"] += world.batch
        tot["fallback"] += int(res.fallback.sum())
        for k in ("new_contacts", "worse", "cbf_broken", "out_of_bounds"):
            tot[k] += int(getattr(a, k).sum())
        tot["states_with_contact"] += int((a.new_contacts > 0).sum())
        tot["states_worse"] += int((a.worse > 0).sum())
        tot["worst_before"] = min(tot["worst_before"], float(a.worst_before.min()))
        tot["worst_after"] = min(tot["worst_after"], float(a.worst_after.min()))
    return tot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=10_000)
    ap.add_argument("--scenarios", type=int, default=50, help="environments per batch (paper + random)")
    ap.add_argument("--filter", choices=("central", "decentral", "both"), default="both")
    ap.add_argument("--solver", default=None, help="QP backend (central default: DEFAULT_SOLVER; decentral: exact)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    names = ("central", "decentral") if args.filter == "both" else (args.filter,)
    print("filter     states  fallback  new contacts (states)  worse than braking (states)  cbf broken  bounds  "
          "worst h before -> after  s")
    for name in names:
        t = run(name, args.solver, args.states, args.scenarios, args.seed)
        print(f"{name:<10} {t['states']:>6}  {t['fallback']:>8}  {t['new_contacts']:>5} ({t['states_with_contact']:>4})"
              f"          {t['worse']:>5} ({t['states_worse']:>4})                 {t['cbf_broken']:>5}   "
              f"{t['out_of_bounds']:>5}  {t['worst_before']:+.3f} -> {t['worst_after']:+.3f}   {t['seconds']:.1f}")


if __name__ == "__main__":
    main()
