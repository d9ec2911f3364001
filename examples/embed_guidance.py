"""Embed a formctl controller in another control loop, one step at a time.

The stages are plain objects: ask the guidance law for a proposal, optionally certify it with a
safety filter, and apply it to your own plant. Here the "plant" is formctl's unicycle step, but
any robot interface that takes ``(v, omega)`` per robot works the same way.

Run: ``.venv/bin/python examples/embed_guidance.py``
"""

from __future__ import annotations

import numpy as np

from formctl import build_world, paper_scenario
from formctl.dynamics import clip_controls, unicycle_step
from formctl.kabsch import formation_error, kabsch_project
from formctl.metrics import goal_distances
from formctl.registry import resolve


def main() -> None:
    world = build_world(paper_scenario())
    law = resolve("guidance", "paper")
    try:  # the CBF-QP filter, if this installation has it
        safety = resolve("filter", "central")
    except Exception as exc:  # noqa: BLE001 - demo: run unfiltered when the filter is unavailable
        print(f"no safety filter ({exc}); running unfiltered")
        safety = None
    poses = world.start.copy()
    state = law.reset(world, poses)
    steps = 0
    while steps < world.horizon:
        steps += 1
        u, state = law.command(poses, world, state)
        if safety is not None:
            u = safety.filter(poses, u, world).controls
        u = clip_controls(u, world.v_max, world.omega_max)
        poses = kabsch_project(unicycle_step(poses, u, world.dt), world.formations, 0.8)
        dist = goal_distances(poses, world.formations, world.goals)
        if (dist <= world.goal_radius).all():
            break
    err = formation_error(poses, world.formations)
    print(f"stopped after {steps} steps ({steps * world.dt:.1f} s); goal distances {np.round(dist[0], 3)} m; "
          f"formation error {np.round(err[0], 4)} m")


if __name__ == "__main__":
    main()
