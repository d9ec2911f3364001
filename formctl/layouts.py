"""Seeded layout families for generalisation studies: passages, swaps, clutter, goals by walls.

Each generator takes a seed (int or numpy Generator) and a formation count ``k`` (2-8) and
returns a `ScenarioConfig` that passed `validate_scenario`. The *structure* of a scenario (its
templates, in order, and its obstacle count) depends only on the family and ``k``, the
*geometry* on the seed, so the episodes of one family and size share a batch (`build_world`).
Templates cycle through ``shapes``: built-in names (``triangle`` 3, ``square`` 4, ``x`` 5 robots)
or explicit ``(n, 2)`` offsets (custom templates; ``LINE4``, ``PENTAGON``, ``HEXAGON`` here are
ready-made ones of 4, 5 and 6 robots). They are registered in `formctl.families.FAMILIES` next
to the scaling families (``grid-crossing``, ``ring``):

* ``gap``: a wall of two large obstacles with one opening barely wider than a formation's
  footprint (its radius, the obstacle margin and 0.3-0.8 m), which every formation crosses;
* ``corridor``: a channel between two rows of obstacles, entered from one end, with the goals
  1.4-2.5 m from the far workspace wall;
* ``swap``: pairs of formations on parallel lanes that exchange ends head-on;
* ``clutter``: 14 small obstacles (radius 0.25-0.5 m) strewn between starts and goals;
* ``near-wall``: goals 1.4-2.5 m from the workspace walls, each beside an obstacle whose
  margin clears the formation by only 0.1-0.5 m.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from formctl.errors import ConfigError
from formctl.formations import template
from formctl.scenario import FormationSpec, ObstacleSpec, ScenarioConfig, validate_scenario

__all__ = ["LAYOUTS", "half_width", "LINE4", "PENTAGON", "HEXAGON", "gap", "corridor", "swap", "clutter", "near_wall"]

Shape = str | Sequence[Sequence[float]]

#: Custom templates (m, formation frame), for families "from the built-in and custom templates".
LINE4 = ((-1.05, 0.0), (-0.35, 0.0), (0.35, 0.0), (1.05, 0.0))
PENTAGON = tuple((0.75 * math.cos(2 * math.pi * i / 5), 0.75 * math.sin(2 * math.pi * i / 5)) for i in range(5))
HEXAGON = tuple((0.8 * math.cos(2 * math.pi * i / 6), 0.8 * math.sin(2 * math.pi * i / 6)) for i in range(6))
DEFAULT_SHAPES: tuple[Shape, ...] = ("triangle", "square", "x", LINE4, PENTAGON, HEXAGON)
HALF = 10.0  # half-width of the workspace, m (the paper's [-10, 10]^2, grown for more than 5 formations)


def half_width(k: int) -> float:
    """Half-width of the square workspace for ``k`` formations, metres."""
    return max(HALF, 1.5 * k + 2.0)


def _spec(shape: Shape, start: np.ndarray, goal: np.ndarray) -> FormationSpec:
    kw = {"shape": shape} if isinstance(shape, str) else {"offsets": tuple(tuple(map(float, p)) for p in shape)}
    return FormationSpec(start=(float(start[0]), float(start[1])), goal=(float(goal[0]), float(goal[1])), **kw)


def _radius(shape: Shape) -> float:
    return float(np.linalg.norm(template(shape), axis=1).max())


def _check_k(k: int, family: str) -> None:
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 2 <= k <= 8:
        raise ConfigError(f"{family}: the formation count must be an integer in 2..8, got {k!r}")


def _sample(family: str, seed: int | np.random.Generator, k: int, shapes: Sequence[Shape],
            draw: Callable[[np.random.Generator, list[Shape]], tuple[list, list]], base: ScenarioConfig | None,
            max_tries: int = 400) -> ScenarioConfig:
    """Rejection-sample ``draw`` until the scenario validates; ``draw`` returns (formations, obstacles)."""
    _check_k(k, family)
    if not shapes:
        raise ConfigError(f"{family}: give at least one shape")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    base = base or ScenarioConfig()
    kinds = [shapes[m % len(shapes)] for m in range(k)]
    name = f"{family}-{k}" + (f"-{seed}" if isinstance(seed, int | np.integer) else "")
    last = None
    for _ in range(max_tries):
        specs, obstacles = draw(rng, kinds)
        h = half_width(k)
        scen = replace(base.scenario, name=name, workspace=(-h, h, -h, h))
        cfg = replace(base, scenario=scen, formations=tuple(specs), obstacles=tuple(obstacles))
        try:
            validate_scenario(cfg)
        except ConfigError as exc:
            last = exc
            continue
        return cfg
    raise ConfigError(f"{family}: no valid scenario with {k} formations in {max_tries} tries ({last})")


def _column(rng: np.random.Generator, kinds: list[Shape], x: float, span: float, jitter: float = 0.3) -> list[np.ndarray]:
    """``len(kinds)`` points on the vertical line ``x``, evenly over ``[-span, span]``, jittered."""
    ys = np.linspace(-span, span, len(kinds))
    return [np.array([x + rng.uniform(-jitter, jitter), y + rng.uniform(-jitter, jitter)]) for y in ys]


def gap(seed: int | np.random.Generator, k: int = 3, *, shapes: Sequence[Shape] = DEFAULT_SHAPES,
        base: ScenarioConfig | None = None) -> ScenarioConfig:
    """Every formation crosses a wall through one opening barely wider than a formation."""
    margin = (base or ScenarioConfig()).safety.d_safe

    def draw(rng: np.random.Generator, kinds: list[Shape]) -> tuple[list, list]:
        width = 2 * (max(map(_radius, kinds)) + margin) + rng.uniform(0.3, 0.8)
        yc, r = rng.uniform(-2.0, 2.0), 4.5
        obstacles = [ObstacleSpec(center=(float(rng.uniform(-1, 1)), yc + width / 2 + r), radius=r),
                     ObstacleSpec(center=(float(rng.uniform(-1, 1)), yc - width / 2 - r), radius=r)]
        starts = _column(rng, kinds, 2.5 - half_width(len(kinds)), 2.6 * (len(kinds) - 1) / 2 + 0.2 * len(kinds))
        goals = _column(rng, kinds, half_width(len(kinds)) - 2.5, 2.6 * (len(kinds) - 1) / 2 + 0.2 * len(kinds))
        order = rng.permutation(len(kinds))
        return [_spec(sh, s, goals[j]) for sh, s, j in zip(kinds, starts, order)], obstacles

    return _sample("gap", seed, k, shapes, draw, base)


def corridor(seed: int | np.random.Generator, k: int = 3, *, shapes: Sequence[Shape] = DEFAULT_SHAPES,
             base: ScenarioConfig | None = None) -> ScenarioConfig:
    """A channel between two rows of obstacles; goals 1.4-2.5 m from the far wall."""

    def draw(rng: np.random.Generator, kinds: list[Shape]) -> tuple[list, list]:
        half = rng.uniform(1.9, 2.6) + max(map(_radius, kinds))  # half-width of the channel, to obstacle edges
        obstacles = []
        for x in (-2.5, 2.5):
            for side in (-1, 1):
                r = float(rng.uniform(1.6, 2.2))
                obstacles.append(ObstacleSpec(center=(x + float(rng.uniform(-0.5, 0.5)), side * (half + r)), radius=r))
        span = 2.6 * (len(kinds) - 1) / 2 + 0.2 * len(kinds)
        starts = _column(rng, kinds, 2.2 - half_width(len(kinds)), span)
        gx = half_width(len(kinds)) - rng.uniform(1.4, 2.5) - max(map(_radius, kinds))
        goals = _column(rng, kinds, gx, span, jitter=0.1)
        return [_spec(sh, s, g) for sh, s, g in zip(kinds, starts, goals)], obstacles

    return _sample("corridor", seed, k, shapes, draw, base)


def swap(seed: int | np.random.Generator, k: int = 2, *, shapes: Sequence[Shape] = DEFAULT_SHAPES,
         base: ScenarioConfig | None = None) -> ScenarioConfig:
    """Pairs of formations exchange the ends of a lane head-on (an odd one out crosses every lane)."""

    def draw(rng: np.random.Generator, kinds: list[Shape]) -> tuple[list, list]:
        lanes = len(kinds) // 2
        ys = np.linspace(-(lanes - 1) * 2.2, (lanes - 1) * 2.2, lanes) if lanes > 1 else np.zeros(1)
        specs = []
        for p, y in enumerate(ys):
            a = np.array([-7.0 + rng.uniform(-0.5, 0.5), y + rng.uniform(-0.2, 0.2)])
            b = np.array([7.0 + rng.uniform(-0.5, 0.5), y + rng.uniform(-0.2, 0.2)])
            specs += [_spec(kinds[2 * p], a, b), _spec(kinds[2 * p + 1], b, a + [0.0, rng.uniform(-0.3, 0.3)])]
        if len(kinds) % 2:
            x = rng.uniform(-1.0, 1.0)
            specs.append(_spec(kinds[-1], np.array([x, -8.0]), np.array([-x, 8.0])))
        return specs, []

    return _sample("swap", seed, k, shapes, draw, base)


def clutter(seed: int | np.random.Generator, k: int = 3, *, n_obstacles: int = 14,
            shapes: Sequence[Shape] = DEFAULT_SHAPES, base: ScenarioConfig | None = None) -> ScenarioConfig:
    """Many small obstacles (radius 0.25-0.5 m) between the starts (left) and the goals (right)."""

    def draw(rng: np.random.Generator, kinds: list[Shape]) -> tuple[list, list]:
        obstacles: list[ObstacleSpec] = []
        while len(obstacles) < n_obstacles:
            h = half_width(len(kinds)) - 2.0
            c, r = rng.uniform([-4.5, -h], [4.5, h]), float(rng.uniform(0.25, 0.5))
            if all(math.dist(c, o.center) > r + o.radius + 1.0 for o in obstacles):
                obstacles.append(ObstacleSpec(center=(float(c[0]), float(c[1])), radius=r))
        span = 2.6 * (len(kinds) - 1) / 2 + 0.3 * len(kinds)
        h = half_width(len(kinds))
        starts, goals = _column(rng, kinds, 2.0 - h, span), _column(rng, kinds, h - 2.0, span)
        order = rng.permutation(len(kinds))
        return [_spec(sh, s, goals[j]) for sh, s, j in zip(kinds, starts, order)], obstacles

    return _sample("clutter", seed, k, shapes, draw, base)


def near_wall(seed: int | np.random.Generator, k: int = 3, *, shapes: Sequence[Shape] = DEFAULT_SHAPES,
              base: ScenarioConfig | None = None) -> ScenarioConfig:
    """Goals 1.4-2.5 m from the workspace walls, each beside an obstacle that clears it by 0.1-0.5 m."""
    margin = (base or ScenarioConfig()).safety.d_safe

    def draw(rng: np.random.Generator, kinds: list[Shape]) -> tuple[list, list]:
        specs, obstacles = [], []
        angles = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(len(kinds)) / len(kinds)
        for sh, a in zip(kinds, angles):
            rho = _radius(sh)
            d_wall = rng.uniform(1.4, 2.5) + rho
            direction = np.array([math.cos(a), math.sin(a)])
            h = half_width(len(kinds))
            g = np.clip(direction * 2 * h, -(h - d_wall), h - d_wall)
            s = -direction * rng.uniform(4.0, 6.0)
            r = float(rng.uniform(0.5, 0.9))
            side = np.array([-direction[1], direction[0]]) * rng.choice([-1.0, 1.0])
            o = g + side * (rho + margin + r + rng.uniform(0.1, 0.5))
            specs.append(_spec(sh, s, g))
            obstacles.append(ObstacleSpec(center=(float(o[0]), float(o[1])), radius=r))
        return specs, obstacles

    return _sample("near-wall", seed, k, shapes, draw, base)


#: Family name -> generator ``(seed, k, **options) -> ScenarioConfig``.
LAYOUTS: dict[str, Callable[..., ScenarioConfig]] = {
    "gap": gap, "corridor": corridor, "swap": swap, "clutter": clutter, "near-wall": near_wall,
}
