"""Run a formctl controller inside your own loop: your plant, your integrator, your control period.

Two custom formations (a line of three and a diamond of four) swap sides past two obstacles.
The plant is not formctl's: a unicycle integrated with RK4 at dt = 0.05 s plus a little
Gaussian noise, standing in for a robot interface. formctl only decides ``(v, omega)``.

Run: ``.venv/bin/python examples/embed_controller.py`` (prints one line per guidance law and
exits non-zero if a goal is missed, two robots come closer than ``d_min``, a robot body touches
an obstacle or a control leaves its bounds).
"""

from __future__ import annotations

import sys

import numpy as np

import formctl

DT = 0.05  # s: the control period of *this* loop; the World must say the same (the filter assumes it)
LINE = np.array([[-0.6, 0.0], [0.0, 0.0], [0.6, 0.0]])  # m, formation frame (x forward, y left)
DIAMOND = np.array([[0.7, 0.0], [0.0, 0.7], [-0.7, 0.0], [0.0, -0.7]])
STARTS = np.array([[-4.5, -1.5], [4.5, 1.5]])  # centroids, m
GOALS = np.array([[4.5, -1.0], [-4.5, 1.0]])
OBSTACLES = np.array([[0.0, -2.2, 0.8], [0.2, 2.0, 0.7]])  # [x, y, r], m


def rk4_unicycle(poses: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """The plant: ``x' = v cos(theta), y' = v sin(theta), theta' = omega``, one RK4 step of ``dt`` s."""

    def f(p: np.ndarray) -> np.ndarray:
        return np.stack([u[:, 0] * np.cos(p[:, 2]), u[:, 0] * np.sin(p[:, 2]), u[:, 1]], axis=-1)

    k1 = f(poses)
    k2 = f(poses + 0.5 * dt * k1)
    k3 = f(poses + 0.5 * dt * k2)
    k4 = f(poses + dt * k3)
    nxt = poses + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    nxt[:, 2] = np.arctan2(np.sin(nxt[:, 2]), np.cos(nxt[:, 2]))
    return nxt


def start_poses() -> np.ndarray:
    """Robots formation by formation (line first, then diamond), each template facing its goal."""
    out = []
    for tmpl, start, goal in zip((LINE, DIAMOND), STARTS, GOALS):
        h = np.arctan2(*(goal - start)[::-1])
        rot = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
        xy = (tmpl - tmpl.mean(0)) @ rot.T + start
        out.append(np.column_stack([xy, np.full(len(xy), h)]))
    return np.concatenate(out)


def run(guidance: str, seed: int = 0, max_steps: int = 4000) -> dict[str, float]:
    """One episode in this loop; returns what the caller checks."""
    world = formctl.World.from_arrays(
        offsets=[LINE, DIAMOND], goals=GOALS, obstacles=OBSTACLES, workspace=(-7.0, 7.0, -5.0, 5.0),
        dt=DT, v_max=1.0, omega_max=2.0,
    )
    # the paper law keeps the formation only with the Kabsch projection; as a controller, its control form
    ctl = formctl.Controller(world, guidance=guidance, filter="central", projection="control")
    rng = np.random.default_rng(seed)
    groups = [np.arange(3), np.arange(3, 7)]
    poses = start_poses()
    ctl.reset(poses)
    worst_pair, worst_body, worst_u = np.inf, np.inf, 0.0
    step = 0
    while step < max_steps:
        step += 1
        u = ctl(poses)
        worst_u = max(worst_u, float(np.max(np.abs(u) / [world.v_max, world.omega_max])))
        poses = rk4_unicycle(poses, u, DT)
        poses[:, :2] += rng.normal(0.0, 0.001, (len(poses), 2))  # 1 mm of unmodelled motion per step
        d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1)
        worst_pair = min(worst_pair, float(d[np.triu_indices(len(poses), 1)].min()))
        body = np.linalg.norm(poses[:, None, :2] - OBSTACLES[None, :, :2], axis=-1) - OBSTACLES[:, 2] - world.robot_radius
        worst_body = min(worst_body, float(body.min()))
        dist = [np.linalg.norm(poses[g, :2].mean(0) - goal) for g, goal in zip(groups, GOALS)]
        if max(dist) <= world.goal_radius:
            break
    return {"reached": max(dist) <= world.goal_radius, "time": step * DT, "min_pair": worst_pair,
            "min_body_clearance": worst_body, "max_u_over_bound": worst_u, "d_min": world.d_min}


def main() -> int:
    ok = True
    for guidance in ("virtual", "paper"):
        r = run(guidance)
        good = r["reached"] and r["min_pair"] >= r["d_min"] and r["min_body_clearance"] >= 0 and r["max_u_over_bound"] <= 1
        ok &= bool(good)
        print(f"{guidance:8s} goals {'reached' if r['reached'] else 'MISSED'} in {r['time']:.2f} s; "
              f"closest pair {r['min_pair']:.3f} m (d_min {r['d_min']}); closest body to an obstacle "
              f"{r['min_body_clearance']:.3f} m; largest |u| / bound {r['max_u_over_bound']:.3f}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
