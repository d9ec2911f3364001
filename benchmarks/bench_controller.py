"""Time of one `formctl.Controller` call against the same stages called one by one, 12 robots.

The controller: paper guidance, the shipped residual TD3 exported to ``.npz`` (numpy forward,
no torch at run time), the min-rule gate and the central CBF-QP filter. The baseline calls
exactly those stage objects by hand, as an embedding user without the facade would:
``guidance.command`` -> ``corrector.residual`` -> ``gate.gate`` -> ``u_g + lambda u_res`` ->
``filter.filter`` -> clip. Both replay the same poses, recorded along a closed-loop run of the
paper preset, so the filter is active on the steps where it is in the real loop.

Prints median and p99 (microseconds, each instance the fastest of ``--repeat`` calls so that
other load on the machine does not inflate it) and the facade's overhead ratio. Needs the
``rl`` extra once, to export the policy. Run it alone on one core::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_controller.py
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import formctl
from formctl.dynamics import clip_controls
from formctl.registry import resolve
from formctl.rl.export import export_policy
from formctl.rl.exported import NumpyPolicy


def _time(fn, poses: np.ndarray, repeat: int) -> np.ndarray:  # noqa: ANN001 - a callable of one pose array
    out = np.empty(len(poses))
    for i, p in enumerate(poses):
        best = np.inf
        for _ in range(repeat):
            t = time.perf_counter()
            fn(p)
            best = min(best, time.perf_counter() - t)
        out[i] = best
    return out * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="recorded poses replayed")
    ap.add_argument("--repeat", type=int, default=5, help="calls per instance (fastest kept)")
    args = ap.parse_args()

    world = formctl.load_world("paper")
    with tempfile.TemporaryDirectory() as tmp:
        path = export_policy(resolve("controller", "residual-td3"), Path(tmp) / "td3.npz", format="npz")
        ctl = formctl.Controller(world, guidance="paper", corrector=path, filter="central")
    assert isinstance(ctl.pipeline.corrector, NumpyPolicy)
    rec = formctl.simulate(world, ctl.pipeline, horizon=args.steps)
    poses = rec.poses[0, : args.steps]

    pipe = ctl.pipeline
    guidance, corrector, gate, safety = pipe.guidance, pipe.corrector, pipe.gate, pipe.safety_filter

    def by_hand(p: np.ndarray) -> np.ndarray:
        pb = p[None]
        u_g, _ = guidance.command(pb, world, None)
        u = u_g + gate.gate(pb, world)[..., None] * corrector.residual(pb, world, u_g)
        u = safety.filter(pb, u, world).controls
        return clip_controls(u, world.v_max, world.omega_max)[0]

    ctl.reset(poses[0])
    for p in poses[:20]:  # compile and warm both paths
        np.testing.assert_array_equal(ctl(p), by_hand(p))
    rows = []
    for _ in range(3):  # interleave rounds so drift in machine load hits both alike
        t_hand = _time(by_hand, poses, args.repeat)
        t_ctl = _time(ctl, poses, args.repeat)
        rows.append((np.median(t_hand), np.percentile(t_hand, 99), np.median(t_ctl), np.percentile(t_ctl, 99)))
    med_h, p99_h, med_c, p99_c = np.median(np.array(rows), axis=0)
    print(f"12 robots, paper guidance + residual TD3 (.npz) + min-rule gate + central filter, {len(poses)} poses")
    print(f"{'':22s}{'median us':>12s}{'p99 us':>10s}")
    print(f"{'stages one by one':22s}{med_h:12.1f}{p99_h:10.1f}")
    print(f"{'Controller call':22s}{med_c:12.1f}{p99_c:10.1f}")
    print(f"facade overhead: median x{med_c / med_h:.3f}, p99 x{p99_c / p99_h:.3f} (target <= 1.10; median < 200 us)")


if __name__ == "__main__":
    main()
