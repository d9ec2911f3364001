"""Scenario generators: the built-in ``paper`` preset and the seeded random scenario.

`PRESETS` maps the names `formctl.scenario.load_scenario` accepts to functions returning a
`ScenarioConfig`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from formctl.errors import ConfigError
from formctl.formations import template
from formctl.scenario import FormationSpec, ObstacleSpec, ScenarioConfig, ScenarioSection, validate_scenario

__all__ = ["paper_scenario", "random_scenario", "PRESETS"]


def paper_scenario() -> ScenarioConfig:
    """The built-in ``paper`` preset (Table I).

    12 robots in a triangle (3), a square (4) and an X (5) in [-10, 10]^2 with three obstacles.
    The paper gives no coordinates; ours make the triangle's and the square's paths cross in
    the middle, between obstacles, while the X crosses both from the right.
    """
    return ScenarioConfig(
        scenario=ScenarioSection(name="paper"),
        formations=(
            FormationSpec(start=(-7.5, -6.5), goal=(6.5, 6.0), shape="triangle"),
            FormationSpec(start=(-7.5, 6.5), goal=(6.5, -6.0), shape="square"),
            FormationSpec(start=(7.5, 0.5), goal=(-7.0, -1.0), shape="x"),
        ),
        obstacles=(
            ObstacleSpec(center=(-2.5, 2.5), radius=1.0),
            ObstacleSpec(center=(2.5, -2.0), radius=1.2),
            ObstacleSpec(center=(1.5, 4.0), radius=0.8),
        ),
    )


def random_scenario(
    seed: int | np.random.Generator,
    *,
    shapes: Sequence[str] = ("triangle", "square", "x"),
    n_obstacles: int = 3,
    base: ScenarioConfig | None = None,
    min_travel: float = 8.0,
    max_tries: int = 10_000,
) -> ScenarioConfig:
    """A seeded random scenario that is valid by construction.

    Obstacles (radius 0.6-1.4 m) lie in the middle of the workspace; starts and goals are drawn
    so that every formation fits clear of the obstacles (with 0.3 m to spare beyond d_safe) and
    of the other formations (0.5 m beyond d_group), and each start is at least ``min_travel``
    metres from its goal. The same seed gives the same scenario.

    Parameters
    ----------
    seed : int or numpy Generator
    shapes : sequence of str
        One formation per entry.
    n_obstacles : int
    base : ScenarioConfig, optional
        Supplies the scenario, robots and safety sections (default: the paper's values).
    min_travel : float
        Minimum start-to-goal distance, metres.
    max_tries : int
        Rejection-sampling budget before a `ConfigError` is raised.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    base = base or ScenarioConfig()
    xmin, xmax, ymin, ymax = base.scenario.workspace
    safety = base.safety
    radii = [float(np.linalg.norm(template(s), axis=1).max()) for s in shapes]
    margin_edge = max(radii) + 0.5
    for _ in range(max_tries):
        obstacles = []
        for _k in range(n_obstacles):
            for _t in range(100):
                c = rng.uniform([xmin * 0.6, ymin * 0.6], [xmax * 0.6, ymax * 0.6])
                r = float(rng.uniform(0.6, 1.4))
                if all(math.dist(c, o.center) > r + o.radius + 1.0 for o in obstacles):
                    obstacles.append(ObstacleSpec(center=(float(c[0]), float(c[1])), radius=r))
                    break
        if len(obstacles) < n_obstacles:
            continue

        def clear(p: np.ndarray, rad: float, obstacles: list[ObstacleSpec] = obstacles) -> bool:
            return all(
                math.dist(p, o.center) > o.radius + rad + safety.d_safe + safety.d_min + 0.3 for o in obstacles
            )

        lo = np.array([xmin + margin_edge, ymin + margin_edge])
        hi = np.array([xmax - margin_edge, ymax - margin_edge])
        specs: list[FormationSpec] = []
        ok = True
        for shape, rad in zip(shapes, radii):
            for _t in range(200):
                start = rng.uniform(lo, hi)
                goal = rng.uniform(lo, hi)
                if np.linalg.norm(goal - start) < min_travel or not (clear(start, rad) and clear(goal, rad)):
                    continue
                sep = safety.d_group + 0.5
                if any(math.dist(start, f.start) < sep or math.dist(goal, f.goal) < sep for f in specs):
                    continue
                specs.append(
                    FormationSpec(
                        start=(float(start[0]), float(start[1])), goal=(float(goal[0]), float(goal[1])), shape=shape
                    )
                )
                break
            else:
                ok = False
                break
        if not ok:
            continue
        name = f"random-{seed}" if isinstance(seed, int) else "random"
        cfg = replace(base, scenario=replace(base.scenario, name=name), formations=tuple(specs), obstacles=tuple(obstacles))
        try:
            validate_scenario(cfg)
        except ConfigError:
            continue
        return cfg
    raise ConfigError(f"random_scenario: no valid scenario found in {max_tries} tries; loosen the workspace or counts")


#: Preset name -> function returning the scenario.
PRESETS: dict[str, Callable[[], ScenarioConfig]] = {"paper": paper_scenario, "random": lambda: random_scenario(0)}
