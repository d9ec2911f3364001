"""Scenario configuration: typed, frozen dataclasses filled from TOML, validated on load.

A `ScenarioConfig` describes one scenario (the TOML contract of DESIGN.md). `build_world`
compiles one or several scenarios that share their formation set into a batched `World`,
the object every pipeline stage reads.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from formctl.errors import ConfigError
from formctl.formations import FormationSet, template, validate_template

__all__ = [
    "ScenarioSection",
    "RobotsSection",
    "SafetySection",
    "FormationSpec",
    "ObstacleSpec",
    "ScenarioConfig",
    "World",
    "load_scenario",
    "parse_scenario",
    "paper_scenario",
    "random_scenario",
    "build_world",
    "validate_scenario",
    "scenario_to_toml",
    "PRESETS",
]


@dataclass(frozen=True)
class ScenarioSection:
    """``[scenario]``: name, workspace ``[xmin, xmax, ymin, ymax]`` (m), dt (s), horizon (steps), goal_radius (m)."""

    name: str = "paper"
    workspace: tuple[float, float, float, float] = (-10.0, 10.0, -10.0, 10.0)
    dt: float = 0.2
    horizon: int = 640
    goal_radius: float = 0.18


@dataclass(frozen=True)
class RobotsSection:
    """``[robots]``: input bounds v_max (m/s), omega_max (rad/s) and body radius (m)."""

    v_max: float = 1.4
    omega_max: float = 2.2
    radius: float = 0.15


@dataclass(frozen=True)
class SafetySection:
    """``[safety]``: d_min between robot centres, d_safe obstacle margin, d_group centroid separation (m)."""

    d_min: float = 0.30
    d_safe: float = 0.30
    d_group: float = 2.5


@dataclass(frozen=True)
class FormationSpec:
    """One ``[[formations]]`` entry.

    ``shape`` is triangle | square | x, or ``offsets`` gives explicit slots (m). ``heading``
    (rad) orients the template and the robots; when omitted it points from start to goal.
    """

    start: tuple[float, float]
    goal: tuple[float, float]
    shape: str | None = None
    offsets: tuple[tuple[float, float], ...] | None = None
    scale: float = 1.0
    heading: float | None = None
    name: str | None = None

    def label(self, index: int) -> str:
        """Display name: the given name, else the shape, else ``formation{index}``."""
        return self.name or self.shape or f"formation{index}"

    def template(self) -> np.ndarray:
        """Centred, scaled offsets ``(n, 2)`` in the formation frame."""
        return template(self.offsets if self.offsets is not None else self.shape, self.scale)

    def start_heading(self) -> float:
        """Heading used at the start (rad)."""
        if self.heading is not None:
            return float(self.heading)
        return math.atan2(self.goal[1] - self.start[1], self.goal[0] - self.start[0])


@dataclass(frozen=True)
class ObstacleSpec:
    """One ``[[obstacles]]`` entry: circle centre (m) and radius (m)."""

    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class ScenarioConfig:
    """A whole scenario file."""

    scenario: ScenarioSection = field(default_factory=ScenarioSection)
    robots: RobotsSection = field(default_factory=RobotsSection)
    safety: SafetySection = field(default_factory=SafetySection)
    formations: tuple[FormationSpec, ...] = ()
    obstacles: tuple[ObstacleSpec, ...] = ()

    def formation_set(self) -> FormationSet:
        """The stacked templates of all formations."""
        return FormationSet.from_templates(
            [f.template() for f in self.formations], [f.label(m) for m, f in enumerate(self.formations)]
        )

    def start_poses(self) -> np.ndarray:
        """Start poses ``(N, 3)``: the template rotated by the heading, placed at the start centroid."""
        poses = []
        for f in self.formations:
            h = f.start_heading()
            rot = np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])
            xy = f.template() @ rot.T + np.asarray(f.start, float)
            poses.append(np.column_stack([xy, np.full(len(xy), h)]))
        return np.concatenate(poses, axis=0)


# --------------------------------------------------------------------------- parsing


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _vector(value: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(f"{where}: expected a list of {n} numbers, got {value!r}")
    return tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))


def _section(cls: type, data: Any, where: str, converters: Mapping[str, Any]) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    known = {f.name for f in fields(cls)}
    for key in data:
        if key not in known:
            raise ConfigError(f"{where}.{key}: unknown key (known: {', '.join(sorted(known))})")
    kwargs = {}
    for key, value in data.items():
        conv = converters.get(key)
        kwargs[key] = conv(value, f"{where}.{key}") if conv else value
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a required key is missing
        missing = [f.name for f in fields(cls) if f.name not in data and f.default is f.default_factory]  # type: ignore[misc]
        raise ConfigError(f"{where}: missing required key(s) {', '.join(missing) or '?'}") from exc


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(f"{where}: expected a positive integer, got {value!r}")
    return value


def _positive(value: Any, where: str) -> float:
    x = _number(value, where)
    if x <= 0:
        raise ConfigError(f"{where}: must be > 0, got {value!r}")
    return x


def _nonneg(value: Any, where: str) -> float:
    x = _number(value, where)
    if x < 0:
        raise ConfigError(f"{where}: must be >= 0, got {value!r}")
    return x


def _offsets(value: Any, where: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: expected a non-empty list of [x, y] pairs")
    return tuple(_vector(v, 2, f"{where}[{i}]") for i, v in enumerate(value))  # type: ignore[misc]


def parse_scenario(data: Mapping[str, Any], source: str = "scenario") -> ScenarioConfig:
    """Build and validate a `ScenarioConfig` from a parsed TOML mapping.

    Raises
    ------
    ConfigError
        Naming the offending field, e.g. ``formations[1].goal``.
    """
    top = {"scenario", "robots", "safety", "formations", "obstacles"}
    for key in data:
        if key not in top:
            raise ConfigError(f"{source}: unknown top-level key {key!r} (known: {', '.join(sorted(top))})")
    scen = _section(
        ScenarioSection,
        data.get("scenario", {}),
        "scenario",
        {
            "name": _string,
            "workspace": lambda v, w: _vector(v, 4, w),
            "dt": _positive,
            "horizon": _positive_int,
            "goal_radius": _positive,
        },
    )
    robots = _section(
        RobotsSection, data.get("robots", {}), "robots", {"v_max": _positive, "omega_max": _positive, "radius": _nonneg}
    )
    safety = _section(
        SafetySection, data.get("safety", {}), "safety", {"d_min": _nonneg, "d_safe": _nonneg, "d_group": _nonneg}
    )
    raw_f = data.get("formations", [])
    if not isinstance(raw_f, list) or not raw_f:
        raise ConfigError("formations: expected at least one [[formations]] entry")
    conv_f = {
        "start": lambda v, w: _vector(v, 2, w),
        "goal": lambda v, w: _vector(v, 2, w),
        "shape": _string,
        "offsets": _offsets,
        "scale": _positive,
        "heading": _number,
        "name": _string,
    }
    formations = tuple(_section(FormationSpec, f, f"formations[{i}]", conv_f) for i, f in enumerate(raw_f))
    raw_o = data.get("obstacles", [])
    if not isinstance(raw_o, list):
        raise ConfigError("obstacles: expected a list of [[obstacles]] entries")
    conv_o = {"center": lambda v, w: _vector(v, 2, w), "radius": _positive}
    obstacles = tuple(_section(ObstacleSpec, o, f"obstacles[{i}]", conv_o) for i, o in enumerate(raw_o))
    cfg = ScenarioConfig(scen, robots, safety, formations, obstacles)
    validate_scenario(cfg)
    return cfg


def validate_scenario(cfg: ScenarioConfig) -> None:
    """Check the geometric consistency of a scenario.

    Refuses: an empty or inverted workspace, a shape that is both or neither given, a template
    tighter than d_min, a start or goal outside the workspace, a robot starting within
    ``r_l + d_safe`` of an obstacle, two formations whose start centroids are closer than
    d_group or whose robots are closer than d_min, and two goals closer than d_group (the
    separation constraint would make success impossible).
    """
    s = cfg.scenario
    xmin, xmax, ymin, ymax = s.workspace
    if not (xmin < xmax and ymin < ymax):
        raise ConfigError(f"scenario.workspace: need xmin < xmax and ymin < ymax, got {list(s.workspace)}")
    d_min = cfg.safety.d_min

    def inside(p: Sequence[float]) -> bool:
        return xmin <= p[0] <= xmax and ymin <= p[1] <= ymax

    for m, f in enumerate(cfg.formations):
        where = f"formations[{m}]"
        if (f.shape is None) == (f.offsets is None):
            raise ConfigError(f"{where}: give exactly one of 'shape' or 'offsets'")
        try:
            offs = f.template()
        except ConfigError as exc:
            raise ConfigError(f"{where}.{'shape' if f.shape is not None else 'offsets'}: {exc}") from None
        validate_template(offs, d_min, name=f"{where} ({f.label(m)})")
        if not inside(f.goal):
            raise ConfigError(f"{where}.goal: {list(f.goal)} is outside the workspace {list(s.workspace)}")
        if not inside(f.start):
            raise ConfigError(f"{where}.start: {list(f.start)} is outside the workspace {list(s.workspace)}")
    poses = cfg.start_poses()
    fs = cfg.formation_set()
    for k, o in enumerate(cfg.obstacles):
        d = np.linalg.norm(poses[:, :2] - np.asarray(o.center), axis=1) - o.radius
        i = int(np.argmin(d))
        if d[i] < cfg.safety.d_safe:
            m = int(fs.group[i])
            slot = i - int(np.flatnonzero(fs.group == m)[0])
            raise ConfigError(
                f"formations[{m}].start: robot {slot} of '{fs.names[m]}' (robot {i}) starts {d[i]:.3f} m from the "
                f"edge of obstacles[{k}], inside its margin d_safe = {cfg.safety.d_safe} m"
            )
    for a in range(len(cfg.formations)):
        for b in range(a + 1, len(cfg.formations)):
            fa, fb = cfg.formations[a], cfg.formations[b]
            dc = math.dist(fa.start, fb.start)
            if dc < cfg.safety.d_group:
                raise ConfigError(
                    f"formations[{b}].start: centroid {dc:.3f} m from formations[{a}].start, closer than "
                    f"d_group = {cfg.safety.d_group} m (formations overlap)"
                )
            dg = math.dist(fa.goal, fb.goal)
            if dg < cfg.safety.d_group:
                raise ConfigError(
                    f"formations[{b}].goal: {dg:.3f} m from formations[{a}].goal, closer than d_group = "
                    f"{cfg.safety.d_group} m, so both cannot be reached"
                )
    d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1)
    d[fs.group[:, None] == fs.group[None, :]] = np.inf
    if np.isfinite(d).any() and d.min() < d_min:
        i, j = np.unravel_index(np.argmin(d), d.shape)
        raise ConfigError(f"formations[{fs.group[j]}].start: robot {j} overlaps robot {i} of formations[{fs.group[i]}]")


def load_scenario(source: str | Path) -> ScenarioConfig:
    """Load a scenario from a TOML path or a preset name (``paper``, ``random``, ``random:SEED``).

    Raises
    ------
    ConfigError
        For a missing file, invalid TOML, or any invalid field (named in the message).
    """
    text = str(source)
    if text in PRESETS:
        return PRESETS[text]()
    if text.startswith("random:"):
        try:
            seed = int(text.split(":", 1)[1])
        except ValueError:
            raise ConfigError(f"scenario {text!r}: expected random:SEED with an integer seed") from None
        return random_scenario(seed)
    path = Path(text)
    if not path.is_file():
        raise ConfigError(f"scenario {text!r}: no such file, and not a preset ({', '.join(PRESETS)})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return parse_scenario(data, source=str(path))


def scenario_to_toml(cfg: ScenarioConfig) -> str:
    """Write a scenario in the TOML contract (round-trips through `load_scenario`)."""

    def val(v: Any) -> str:
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else repr(v)

    lines = []
    for sec in ("scenario", "robots", "safety"):
        lines.append(f"[{sec}]")
        obj = getattr(cfg, sec)
        lines += [f"{f.name} = {val(getattr(obj, f.name))}" for f in fields(obj)]
        lines.append("")
    for f in cfg.formations:
        lines.append("[[formations]]")
        lines += [f"{k.name} = {val(getattr(f, k.name))}" for k in fields(f) if getattr(f, k.name) is not None]
        lines.append("")
    for o in cfg.obstacles:
        lines += ["[[obstacles]]", f"center = {val(o.center)}", f"radius = {val(o.radius)}", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- presets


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


PRESETS: dict[str, Any] = {"paper": paper_scenario, "random": lambda: random_scenario(0)}


# --------------------------------------------------------------------------- compiled world


@dataclass(frozen=True)
class World:
    """The parameters and geometry of B environments that share one formation set.

    Every pipeline stage reads its inputs from here. Geometry that differs between
    environments carries the batch axis; parameters are scalars shared by all.

    Attributes
    ----------
    formations : FormationSet
        N robots in M formations.
    goals : ndarray, shape (B, M, 2)
        Goal of every formation centroid, metres.
    obstacles : ndarray, shape (B, L, 3)
        ``[x, y, r]`` of every circular obstacle, metres.
    start : ndarray, shape (B, N, 3)
        Start poses.
    workspace : ndarray, shape (4,)
        ``[xmin, xmax, ymin, ymax]``, metres.
    dt, horizon, goal_radius, v_max, omega_max, robot_radius, d_min, d_safe, d_group
        As in the scenario sections (s, steps, m, m/s, rad/s, m, m, m, m).
    names : tuple of str
        Scenario name of every environment.
    """

    formations: FormationSet
    goals: np.ndarray
    obstacles: np.ndarray
    start: np.ndarray
    workspace: np.ndarray
    dt: float
    horizon: int
    goal_radius: float
    v_max: float
    omega_max: float
    robot_radius: float
    d_min: float
    d_safe: float
    d_group: float
    names: tuple[str, ...] = ()

    @property
    def batch(self) -> int:
        """Number of environments B."""
        return self.goals.shape[0]

    @property
    def n_robots(self) -> int:
        """Number of robots N."""
        return self.formations.n_robots

    @property
    def group(self) -> np.ndarray:
        """Formation index of every robot, ``(N,)``."""
        return self.formations.group

    @property
    def bounds(self) -> np.ndarray:
        """``[v_max, omega_max]``."""
        return np.array([self.v_max, self.omega_max])

    def with_goal_radius(self, goal_radius: float) -> World:
        """A copy with another goal radius (for the training curriculum)."""
        return replace(self, goal_radius=float(goal_radius))

    def take(self, index: np.ndarray | Sequence[int] | slice) -> World:
        """The sub-batch of environments ``index``."""
        idx = np.arange(self.batch)[index]
        names = tuple(self.names[i] for i in idx) if self.names else ()
        return replace(
            self, goals=self.goals[idx], obstacles=self.obstacles[idx], start=self.start[idx], names=names
        )


def build_world(configs: ScenarioConfig | Sequence[ScenarioConfig]) -> World:
    """Compile one or several scenarios into a batched `World`.

    All scenarios must share formations (shapes, scales, order), obstacle count and the
    robots/safety/scenario parameters other than the name; goals, starts and obstacle
    positions may differ.

    Raises
    ------
    ConfigError
        If the scenarios cannot share a batch (the message names the field that differs).
    """
    cfgs = [configs] if isinstance(configs, ScenarioConfig) else list(configs)
    if not cfgs:
        raise ConfigError("build_world: need at least one scenario")
    ref = cfgs[0]
    fs = ref.formation_set()
    for i, c in enumerate(cfgs[1:], start=1):
        for sec in ("robots", "safety"):
            if getattr(c, sec) != getattr(ref, sec):
                raise ConfigError(f"scenario {i}: [{sec}] differs from scenario 0; batch only compatible scenarios")
        if replace(c.scenario, name="") != replace(ref.scenario, name=""):
            raise ConfigError(f"scenario {i}: [scenario] parameters differ from scenario 0")
        if len(c.obstacles) != len(ref.obstacles):
            raise ConfigError(f"scenario {i}: {len(c.obstacles)} obstacles, scenario 0 has {len(ref.obstacles)}")
        other = c.formation_set()
        if other.offsets.shape != fs.offsets.shape or not np.allclose(other.offsets, fs.offsets):
            raise ConfigError(f"scenario {i}: formations differ from scenario 0")
    goals = np.array([[f.goal for f in c.formations] for c in cfgs], dtype=float)
    obstacles = np.array([[(*o.center, o.radius) for o in c.obstacles] for c in cfgs], dtype=float).reshape(
        len(cfgs), len(ref.obstacles), 3
    )
    start = np.stack([c.start_poses() for c in cfgs])
    s, r, sf = ref.scenario, ref.robots, ref.safety
    return World(
        formations=fs,
        goals=goals,
        obstacles=obstacles,
        start=start,
        workspace=np.asarray(s.workspace, dtype=float),
        dt=s.dt,
        horizon=s.horizon,
        goal_radius=s.goal_radius,
        v_max=r.v_max,
        omega_max=r.omega_max,
        robot_radius=r.radius,
        d_min=sf.d_min,
        d_safe=sf.d_safe,
        d_group=sf.d_group,
        names=tuple(c.scenario.name for c in cfgs),
    )
