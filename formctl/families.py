"""Seeded families of large scenarios, for scaling studies (used like `random_scenario`).

`FAMILIES` maps a family name to its generator; every generator takes a seed (int or numpy
Generator) first and a size second, and returns a `ScenarioConfig` that went through the normal
`validate_scenario`. The same seed and size give the same scenario.

* ``grid-crossing`` (`grid_crossing`): formations on a square grid at a fixed spacing (constant
  density as the count grows); the grid is cut into 2 x 2 quads and every formation goes to the
  diagonally opposite cell of its quad, so the (up to) four paths of every quad cross at its
  centre. Obstacles sit on a random subset of the corners between quads, away from every path.
* ``ring`` (`ring`): formations evenly spaced on a circle, each going to the antipodal point, so
  every path crosses the centre; a few obstacles inside the ring.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from formctl.errors import ConfigError
from formctl.formations import template
from formctl.layouts import LAYOUTS
from formctl.scenario import FormationSpec, ObstacleSpec, ScenarioConfig, validate_scenario

__all__ = ["FAMILIES", "DEFAULT_SIZES", "grid_crossing", "ring", "make_family", "family_configs", "parse_families"]

_SHAPES = ("triangle", "square", "x")


def _rng(seed: int | np.random.Generator) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _shapes(rng: np.random.Generator, n: int, shapes: Sequence[str]) -> list[str]:
    """``n`` shapes cycling through ``shapes`` (so the robot count is exact).

    The order does not depend on the seed: scenarios of one family and size then share their
    formation set, so their episodes batch together (`formctl.world.build_world`).
    """
    if not shapes:
        raise ConfigError("shapes: give at least one shape")
    return [shapes[k % len(shapes)] for k in range(n)]


def _validated(cfg: ScenarioConfig, family: str) -> ScenarioConfig:
    try:
        validate_scenario(cfg)
    except ConfigError as exc:  # a parameter choice too tight for the safety distances
        raise ConfigError(f"{family}: {exc}; increase the spacing") from None
    return cfg


def grid_crossing(
    seed: int | np.random.Generator,
    n_formations: int,
    *,
    spacing: float = 4.5,
    shapes: Sequence[str] = _SHAPES,
    obstacle_density: float = 0.5,
    jitter: float = 0.25,
    margin: float = 2.0,
    base: ScenarioConfig | None = None,
) -> ScenarioConfig:
    """Formations on a grid whose paths cross quad by quad, at constant density.

    Parameters
    ----------
    seed : int or numpy Generator
    n_formations : int
        Formations, placed row by row on a ``ceil(sqrt(M))``-wide grid (rounded up to even
        dimensions, so every cell has its diagonal partner inside the workspace).
    spacing : float
        Distance between neighbouring grid cells, metres (fixes the density).
    shapes : sequence of str
        Cycled over the formations (shuffled by the seed); the default shapes (3, 4 and 5
        robots) give exactly ``4 M`` robots when ``M`` is a multiple of 3.
    obstacle_density : float
        Fraction, in [0, 1], of the interior quad corners that hold an obstacle (radius 0.4-0.8 m);
        the count is fixed by the size, the corners drawn by the seed.
    jitter : float
        Uniform perturbation of every start and goal, metres.
    margin : float
        Free border around the grid, metres.
    base : ScenarioConfig, optional
        Supplies the scenario, robots and safety sections (default: the paper's values).
    """
    if n_formations < 1:
        raise ConfigError(f"n_formations: expected a positive integer, got {n_formations}")
    if not 0.0 <= obstacle_density <= 1.0:
        raise ConfigError(f"obstacle_density: must be in [0, 1], got {obstacle_density}")
    rng = _rng(seed)
    base = base or ScenarioConfig()
    cols = math.ceil(math.sqrt(n_formations))
    rows = math.ceil(n_formations / cols)
    cols, rows = cols + cols % 2, rows + rows % 2
    cells = [(r, c) for r in range(rows) for c in range(cols)][:n_formations]
    kinds = _shapes(rng, n_formations, shapes)
    x0, y0 = -(cols - 1) * spacing / 2, -(rows - 1) * spacing / 2

    def at(r: float, c: float) -> np.ndarray:
        return np.array([x0 + c * spacing, y0 + r * spacing]) + rng.uniform(-jitter, jitter, 2)

    specs = []
    for (r, c), shape in zip(cells, kinds):
        s, g = at(r, c), at(r ^ 1, c ^ 1)
        specs.append(FormationSpec(start=(float(s[0]), float(s[1])), goal=(float(g[0]), float(g[1])), shape=shape))
    corners = [(a, b) for a in range(rows // 2 - 1) for b in range(cols // 2 - 1)]
    chosen = sorted(rng.permutation(len(corners))[: round(obstacle_density * len(corners))])  # a fixed count
    obstacles = []
    for j in chosen:
        a, b = corners[j]
        o = at(2 * a + 1.5, 2 * b + 1.5)
        obstacles.append(ObstacleSpec(center=(float(o[0]), float(o[1])), radius=float(rng.uniform(0.4, 0.8))))
    half_x, half_y = (cols - 1) * spacing / 2 + margin, (rows - 1) * spacing / 2 + margin
    scen = replace(base.scenario, name=f"grid-crossing-{n_formations}", workspace=(-half_x, half_x, -half_y, half_y))
    cfg = replace(base, scenario=scen, formations=tuple(specs), obstacles=tuple(obstacles))
    return _validated(cfg, "grid_crossing")


def ring(
    seed: int | np.random.Generator,
    k: int,
    *,
    spacing: float = 4.0,
    min_radius: float = 7.0,
    shapes: Sequence[str] = _SHAPES,
    n_obstacles: int = 3,
    jitter: float = 0.2,
    margin: float = 2.5,
    base: ScenarioConfig | None = None,
    max_tries: int = 1000,
) -> ScenarioConfig:
    """``k`` formations on a ring, each bound for the antipodal point; a few obstacles inside.

    Parameters
    ----------
    seed : int or numpy Generator
    k : int
        Formations.
    spacing : float
        Arc length between neighbouring starts, metres (the radius is
        ``max(min_radius, k spacing / 2 pi)``).
    min_radius : float
        Smallest ring radius, metres.
    shapes : sequence of str
        Cycled over the formations, shuffled by the seed.
    n_obstacles : int
        Obstacles (radius 0.5-1.0 m) drawn inside half the ring radius, off the centre and
        clear of every start and goal.
    jitter : float
        Uniform perturbation of every start and goal along the ring, metres of arc.
    margin : float
        Free border around the ring, metres.
    base : ScenarioConfig, optional
    max_tries : int
        Rejection-sampling budget for the obstacles.
    """
    if k < 1:
        raise ConfigError(f"k: expected a positive integer, got {k}")
    rng = _rng(seed)
    base = base or ScenarioConfig()
    radius = max(min_radius, k * spacing / (2 * math.pi))
    kinds = _shapes(rng, k, shapes)
    rho = max(float(np.linalg.norm(template(sh), axis=1).max()) for sh in set(kinds))
    specs = []
    for m, shape in enumerate(kinds):
        a = 2 * math.pi * m / k + rng.uniform(-jitter, jitter) / radius
        g = a + math.pi + rng.uniform(-jitter, jitter) / radius
        specs.append(FormationSpec(start=(radius * math.cos(a), radius * math.sin(a)),
                                   goal=(radius * math.cos(g), radius * math.sin(g)), shape=shape))
    obstacles: list[ObstacleSpec] = []
    for attempt in range(max_tries):
        if len(obstacles) >= n_obstacles:
            break
        if attempt % 100 == 99:  # greedy placement can corner itself: start the obstacles over
            obstacles = []
        rad = float(rng.uniform(0.5, 1.0))
        c = rng.uniform(-0.5 * radius, 0.5 * radius, 2)
        clear_of_ring = np.linalg.norm(c) + rad + rho + base.safety.d_safe + 0.5 < radius
        if not clear_of_ring or np.linalg.norm(c) < 1.5 or any(math.dist(c, o.center) < rad + o.radius + 2.0 for o in obstacles):
            continue
        obstacles.append(ObstacleSpec(center=(float(c[0]), float(c[1])), radius=rad))
    if len(obstacles) < n_obstacles:
        raise ConfigError(f"ring: could not place {n_obstacles} obstacles in {max_tries} tries")
    half = radius + margin
    scen = replace(base.scenario, name=f"ring-{k}", workspace=(-half, half, -half, half))
    cfg = replace(base, scenario=scen, formations=tuple(specs), obstacles=tuple(obstacles))
    return _validated(cfg, "ring")


#: Family name -> generator ``(seed, size, **options) -> ScenarioConfig``: the scaling families
#: here and the generalisation layouts of `formctl.layouts` (gap, corridor, swap, clutter, near-wall).
FAMILIES: dict[str, Callable[..., ScenarioConfig]] = {"grid-crossing": grid_crossing, "ring": ring, **LAYOUTS}

#: Formation count each family uses when none is given (``family:NAME`` as a scenario source).
DEFAULT_SIZES: dict[str, int] = {"grid-crossing": 16, "ring": 6, "gap": 3, "corridor": 3, "swap": 2, "clutter": 3,
                                 "near-wall": 3}


def make_family(name: str, seed: int | np.random.Generator, size: int | None = None, **options) -> ScenarioConfig:
    """The scenario of family ``name`` (a key of `FAMILIES`) for ``seed`` and ``size`` formations.

    ``size`` defaults to the family's `DEFAULT_SIZES` entry.
    """
    try:
        gen = FAMILIES[name]
    except KeyError:
        raise ConfigError(f"family: unknown {name!r}; known: {', '.join(FAMILIES)}") from None
    return gen(seed, DEFAULT_SIZES[name] if size is None else size, **options)


def family_configs(source: str, episodes: int, seed: int) -> list[ScenarioConfig]:
    """Scenarios of a ``family:NAME[:SIZE]`` source: episode ``i`` draws the family with seed ``seed + i``.

    Raises
    ------
    ConfigError
        For a malformed source, an unknown family or a bad size (the message names it).
    """
    parts = source.split(":")
    if len(parts) not in (2, 3) or parts[0] != "family":
        raise ConfigError(f"scenario {source!r}: expected family:NAME or family:NAME:SIZE")
    size = None
    if len(parts) == 3:
        try:
            size = int(parts[2])
        except ValueError:
            raise ConfigError(f"scenario {source!r}: the size must be an integer, got {parts[2]!r}") from None
    return [make_family(parts[1], seed + i, size) for i in range(episodes)]


def parse_families(text: str, flag: str = "families") -> list[tuple[str, int | None]]:
    """The families named by ``text``: a comma list ``NAME[:SIZE],...`` or ``all`` (every family, default sizes).

    ``flag`` prefixes the error messages (the command-line option). Each entry is returned once,
    in order, as ``(name, size)`` with ``size`` None for the family's `DEFAULT_SIZES` entry.

    Raises
    ------
    ConfigError
        For an unknown name (the message names it and lists the valid ones), a size that is not
        a positive integer, or an empty list.
    """
    items = [t.strip() for t in text.split(",") if t.strip()]
    if "all" in items:
        if len(items) > 1:
            raise ConfigError(f"{flag}: 'all' already names every family; give it alone or list names")
        return [(name, None) for name in FAMILIES]
    out: list[tuple[str, int | None]] = []
    for item in items:
        name, _, size_text = item.partition(":")
        if name not in FAMILIES:
            raise ConfigError(f"{flag}: unknown family {name!r}; valid: all, {', '.join(FAMILIES)}")
        size = None
        if size_text:
            try:
                size = int(size_text)
            except ValueError:
                size = 0
            if size < 1:
                raise ConfigError(f"{flag}: {item!r}: the size must be a positive integer, got {size_text!r}")
        if (name, size) not in out:
            out.append((name, size))
    if not out:
        raise ConfigError(f"{flag}: name at least one family, or all ({', '.join(FAMILIES)})")
    return out
