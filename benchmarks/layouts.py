"""Multi-formation layouts for the guidance benchmarks: rings with antipodal goals, grids with crossing paths.

Small, seeded helpers (not a scenario family of the library): ``ring_scenario(seed, n)`` puts
``n`` formations on a circle, each bound for the antipodal point, around a ring of obstacles;
``grid_scenario(seed, rows, cols)`` puts square formations on a grid, each row bound for its own
mirror image (the formations of a row cross each other head on). The seed rotates / jitters the
layout, so episodes differ.
"""

from __future__ import annotations

import math

import numpy as np

from formctl.scenario import FormationSpec, ObstacleSpec, ScenarioConfig, ScenarioSection, validate_scenario

__all__ = ["ring_scenario", "grid_scenario", "LAYOUTS"]

SHAPES = ("triangle", "square", "x")


def ring_scenario(seed: int, n: int = 8, radius: float = 8.0, n_obstacles: int = 6,
                  obstacle_ring: float = 3.6, obstacle_radius: float = 0.7) -> ScenarioConfig:
    """``n`` formations on a circle of ``radius`` m with antipodal goals, obstacles on an inner ring."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * math.pi)
    specs = []
    for k in range(n):
        a = phase + 2 * math.pi * k / n
        start = (radius * math.cos(a), radius * math.sin(a))
        specs.append(FormationSpec(start=start, goal=(-start[0], -start[1]), shape=SHAPES[k % 3]))
    obs = []
    for k in range(n_obstacles):
        a = phase + math.pi / n + 2 * math.pi * k / n_obstacles + rng.uniform(-0.15, 0.15)
        r = obstacle_ring + rng.uniform(-0.4, 0.4)
        obs.append(ObstacleSpec(center=(r * math.cos(a), r * math.sin(a)),
                                radius=obstacle_radius + float(rng.uniform(-0.1, 0.1))))
    cfg = ScenarioConfig(scenario=ScenarioSection(name=f"ring{n}-{seed}"), formations=tuple(specs),
                         obstacles=tuple(obs))
    validate_scenario(cfg)
    return cfg


def grid_scenario(seed: int, rows: int = 5, cols: int = 4, dx: float = 6.0, dy: float = 5.0,
                  n_obstacles: int = 0, half_width: float = 14.0) -> ScenarioConfig:
    """``rows x cols`` squares on a grid; each formation's goal is its mirror image across x = 0.

    The seed jitters the positions (0.2 m); ``n_obstacles`` small obstacles sit between rows.
    """
    rng = np.random.default_rng(seed)
    specs = []
    for i in range(rows):
        for j in range(cols):
            x = (j - (cols - 1) / 2) * dx + float(rng.uniform(-0.2, 0.2))
            y = (i - (rows - 1) / 2) * dy + float(rng.uniform(-0.2, 0.2))
            specs.append(FormationSpec(start=(x, y), goal=(-x, y + float(rng.uniform(-0.2, 0.2))), shape="square"))
    obs = []
    for _ in range(n_obstacles):
        i = int(rng.integers(0, rows - 1))
        y = (i + 0.5 - (rows - 1) / 2) * dy
        obs.append(ObstacleSpec(center=(float(rng.uniform(-6, 6)), y), radius=0.35))
    w = half_width
    cfg = ScenarioConfig(scenario=ScenarioSection(name=f"grid{rows}x{cols}-{seed}", workspace=(-w, w, -w, w)),
                         formations=tuple(specs),
                         obstacles=tuple(obs))
    validate_scenario(cfg)
    return cfg


#: Layout family name -> seeded generator.
LAYOUTS = {
    "ring6": lambda seed: ring_scenario(seed, 6),
    "ring8": lambda seed: ring_scenario(seed, 8),
    "grid16": lambda seed: grid_scenario(seed, 4, 4),
    "grid20": lambda seed: grid_scenario(seed, 5, 4),
}
