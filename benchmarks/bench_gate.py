"""Cost of the ``no-regret`` gate against the paper's min-rule gate, in the same run.

Each layout runs the paper guidance with the shipped residual TD3 (no filter, the paper's state
projection) twice from the same start: once under ``--gate min-rule`` and once under
``--gate no-regret`` (the clearance shield over the re-arming progress monitor). For every
control step it records the wall time of the gate stage, of the policy and of the whole
`formctl.pipeline.Pipeline.step`; the two gates alternate round by round, so that drift in the
machine's load hits both alike. Prints medians in ms (the gate under each, then the policy and
the whole step under no-regret) and the step-time ratio no-regret / min-rule.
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


def _run(gate: str, world, steps: int) -> np.ndarray:
    """Per-step (gate, policy, step) wall times of one rollout, seconds, ``(steps, 3)``."""
    pipe = build_pipeline(PipelineSpec(controller="residual-td3", gate=gate))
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
    print(f"{'layout':36s}{'gate: min-rule':>16s}{'no-regret':>11s}{'policy':>9s}{'step':>9s}{'step ratio':>12s}")
    for family, batch in layouts:
        world = build_world([make_family(family, 1000 + i) for i in range(batch)])
        times = {"min-rule": [], "no-regret": []}
        for _ in range(args.rounds):
            for gate in times:
                times[gate].append(_run(gate, world, args.steps))
        med = {g: np.median(np.concatenate(t), axis=0) * 1e3 for g, t in times.items()}
        label = f"{family} x{batch} ({world.n_robots} robots each)"
        print(f"{label:36s}{med['min-rule'][0]:16.3f}{med['no-regret'][0]:11.3f}"
              f"{med['no-regret'][1]:9.3f}{med['no-regret'][2]:9.3f}{med['no-regret'][2] / med['min-rule'][2]:12.2f}")


if __name__ == "__main__":
    main()
