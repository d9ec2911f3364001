"""Cost of the ``no-regret`` gate against the paper's min-rule gate, in the same run.

Each layout runs the paper guidance with the shipped residual TD3 (no filter, the paper's state
projection) three times from the same start: under ``--gate min-rule``, under ``--gate
no-regret`` (the clearance shield over the re-arming progress monitor) and under no-regret
without the shield's contact-step rules (margins only, the shield before ablation (r) of
docs/rl.md). For every control step it records the wall time of the gate stage, of the policy
and of the whole `formctl.pipeline.Pipeline.step`; the gates alternate round by round, so that
drift in the machine's load hits them alike. Prints medians in ms (the gate under each, then
the policy and the whole step under no-regret), the step-time ratio no-regret / min-rule, and
the step and its ratio for margins only. ``--steps 250`` takes rings into the centre, where
the guidance touches and the contact-step rules act.
Needs the ``rl`` extra. Run it alone on one core::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_gate.py
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from formctl.builder import PipelineSpec, build_pipeline
from formctl.families import make_family
from formctl.world import build_world

#: The gates timed: a label, the ``--gate`` name and shield attributes to set. ``no-regret/margins``
#: is ``no-regret`` without the contact-step rules: the shield judging smallest margins only.
GATES = {"min-rule": ("min-rule", {}), "no-regret": ("no-regret", {}),
         "no-regret/margins": ("no-regret", {"fewer_contacts": False, "full_weight": False})}


def _run(gate: str, world, steps: int) -> np.ndarray:
    """Per-step (gate, policy, step) wall times of one rollout under ``GATES[gate]``, seconds, ``(steps, 3)``."""
    name, settings = GATES[gate]
    pipe = build_pipeline(PipelineSpec(controller="residual-td3", gate=name))
    for key, value in settings.items():
        setattr(pipe.gate, key, value)
    state = pipe.reset(world, world.start)
    poses = world.start
    out = np.empty((steps, 3))
    for k in range(steps):
        t = time.perf_counter()
        res = pipe.step(poses, world, state)
        out[k] = (res.record.timings["gate"], res.record.timings["corrector"], time.perf_counter() - t)
        poses, state = res.poses, res.guidance_state
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100, help="control steps per rollout")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds per gate")
    args = ap.parse_args()
    layouts = [("ring", 1), ("ring", 64), ("grid-crossing", 1), ("grid-crossing", 16)]
    print(f"{'layout':36s}{'gate: min-rule':>16s}{'no-regret':>11s}{'policy':>9s}{'step':>9s}{'step ratio':>12s}"
          f"{'margins only: step':>20s}{'ratio':>7s}")
    for family, batch in layouts:
        world = build_world([make_family(family, 1000 + i) for i in range(batch)])
        times = {gate: [] for gate in GATES}
        for _ in range(args.rounds):
            for gate in times:
                times[gate].append(_run(gate, world, args.steps))
        med = {g: np.median(np.concatenate(t), axis=0) * 1e3 for g, t in times.items()}
        label = f"{family} x{batch} ({world.n_robots} robots each)"
        print(f"{label:36s}{med['min-rule'][0]:16.3f}{med['no-regret'][0]:11.3f}"
              f"{med['no-regret'][1]:9.3f}{med['no-regret'][2]:9.3f}{med['no-regret'][2] / med['min-rule'][2]:12.2f}"
              f"{med['no-regret/margins'][2]:20.3f}{med['no-regret/margins'][2] / med['min-rule'][2]:7.2f}")


if __name__ == "__main__":
    main()
