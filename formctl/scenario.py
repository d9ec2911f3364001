"""Scenario configuration: typed, frozen dataclasses filled from TOML, validated on load.

A `ScenarioConfig` describes one scenario (the TOML contract, docs/scenario.md). The presets and the
random generator live in `formctl.generators`; `formctl.world.build_world` compiles scenarios
into the batched `World` every pipeline stage reads.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields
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
    "load_scenario",
    "parse_scenario",
    "validate_scenario",
    "validate_layout",
    "scenario_to_toml",
    "CHECKS",
    "TOML_FIELDS",
    "LIMITS",
]

#: Size limits of one scenario (a guard against files that would hang or fill memory).
LIMITS = {
    "toml_bytes": 1 << 20,  # 1 MiB
    "formations": 64,
    "robots_per_formation": 64,
    "obstacles": 256,
}


def _key(default: Any = MISSING, unit: str = "", doc: str = "") -> Any:
    """A dataclass field with its unit and meaning in ``metadata`` (rendered by `formctl.scenario_reference.key_reference`)."""
    return field(default=default, metadata={"unit": unit, "doc": doc})


@dataclass(frozen=True)
class ScenarioSection:
    """``[scenario]``: name, workspace ``[xmin, xmax, ymin, ymax]`` (m), dt (s), horizon (steps), goal_radius (m)."""

    name: str = _key("paper", "", "label of the scenario in tables, `metrics.json` and plots")
    workspace: tuple[float, float, float, float] = _key(
        (-10.0, 10.0, -10.0, 10.0), "m", "`[xmin, xmax, ymin, ymax]`: the rectangle robots must stay in")
    dt: float = _key(0.2, "s", "control and integration step (forward Euler)")
    horizon: int = _key(640, "steps", "episode length T; an episode ends earlier when every formation is at its goal")
    goal_radius: float = _key(0.18, "m", "success radius r_g: a formation has arrived when its centroid is this close "
                                         "to its goal")


@dataclass(frozen=True)
class RobotsSection:
    """``[robots]``: input bounds v_max (m/s), omega_max (rad/s) and body radius (m)."""

    v_max: float = _key(1.4, "m/s", "bound on the linear speed: -v_max <= v <= v_max (reversing is allowed)")
    omega_max: float = _key(2.2, "rad/s", "bound on the turn rate: -omega_max <= omega <= omega_max")
    radius: float = _key(0.15, "m", "body radius of every robot (drawn and recorded; the distances below are "
                                    "between centres)")


@dataclass(frozen=True)
class SafetySection:
    """``[safety]``: d_min between robot centres, d_safe obstacle margin, d_group centroid separation (m)."""

    d_min: float = _key(0.30, "m", "smallest allowed distance between two robot centres (closer is a collision)")
    d_safe: float = _key(0.30, "m", "margin kept from every obstacle's edge (closer is a safety violation)")
    d_group: float = _key(2.5, "m", "smallest distance between the centroids of two formations, at the start and "
                                    "between goals")


@dataclass(frozen=True)
class FormationSpec:
    """One ``[[formations]]`` entry.

    ``shape`` is triangle | square | x, or ``offsets`` gives explicit slots (m). ``heading``
    (rad) orients the template and the robots; when omitted it points from start to goal.
    """

    start: tuple[float, float] = _key(unit="m", doc="`[x, y]` of the formation's centroid at the start")
    goal: tuple[float, float] = _key(unit="m", doc="`[x, y]` the centroid must reach (within goal_radius)")
    shape: str | None = _key(None, "", "a built-in template: `triangle` (3 robots, side 1.2 m), `square` (4, side "
                                       "1.2 m), `x` (5: centre and a square of side 1.6 m); give this or `offsets`")
    offsets: tuple[tuple[float, float], ...] | None = _key(
        None, "m", "explicit slots `[[x, y], ...]`, one per robot, in the body frame: +x along the heading, +y to "
                   "its left (centred on their mean); give this or `shape`")
    scale: float = _key(1.0, "", "factor applied to the template's offsets")
    heading: float | None = _key(None, "rad", "orientation of the template and of every robot at the start; "
                                              "omitted: the direction from start to goal")
    name: str | None = _key(None, "", "label in plots and messages; omitted: the shape, else `formation{index}`")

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

    center: tuple[float, float] = _key(unit="m", doc="`[x, y]` of the circle's centre")
    radius: float = _key(unit="m", doc="radius of the circle")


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


_string.describe = "string"  # type: ignore[attr-defined]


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


def _ranged(lo: float, hi: float, *, lo_open: bool = False, unit: str = "") -> Callable[[Any, str], float]:
    """A checker of a finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``); physical ranges."""

    def check(value: Any, where: str) -> float:
        x = _number(value, where)
        if x < lo or (lo_open and x == lo):
            raise ConfigError(f"{where}: must be {'>' if lo_open else '>='} {lo:g}, got {value!r}")
        if x > hi:
            raise ConfigError(f"{where}: {value!r} is outside the physical range {'(' if lo_open else '['}{lo:g}, "
                              f"{hi:g}]{' ' + unit if unit else ''}")
        return x

    check.describe = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"  # type: ignore[attr-defined]
    return check


def _ranged_int(lo: int, hi: int) -> Callable[[Any, str], int]:
    def check(value: Any, where: str) -> int:
        v = _positive_int(value, where)
        if not lo <= v <= hi:
            raise ConfigError(f"{where}: {v} is outside [{lo}, {hi}]")
        return v

    check.describe = f"integer in [{lo:,}, {hi:,}]"  # type: ignore[attr-defined]
    return check


def _ranged_vector(n: int, bound: float) -> Callable[[Any, str], tuple[float, ...]]:
    def check(value: Any, where: str) -> tuple[float, ...]:
        vec = _vector(value, n, where)
        for i, x in enumerate(vec):
            if abs(x) > bound:
                raise ConfigError(f"{where}[{i}]: {x!r} is outside the physical range [-{bound:g}, {bound:g}] m")
        return vec

    check.describe = f"{n} numbers, each in [-{bound:g}, {bound:g}]"  # type: ignore[attr-defined]
    return check


#: Coordinates (m) beyond this are refused: float error would swamp centimetre margins.
COORD_MAX = 1e4


def _offsets(value: Any, where: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: expected a non-empty list of [x, y] pairs")
    if len(value) > LIMITS["robots_per_formation"]:
        raise ConfigError(f"{where}: {len(value)} robots, more than the limit of {LIMITS['robots_per_formation']}")
    return tuple(_ranged_vector(2, 1e3)(v, f"{where}[{i}]") for i, v in enumerate(value))  # type: ignore[misc]


_offsets.describe = f"1-{LIMITS['robots_per_formation']} pairs, each number in [-1000, 1000]"  # type: ignore[attr-defined]


#: Converter-checkers of every scalar and vector field, by section: ``check(value, where)``
#: returns the value or raises `ConfigError` naming ``where``. `parse_scenario` and
#: `formctl.world.World.from_arrays` both check their inputs with these.
CHECKS: dict[str, dict[str, Callable[[Any, str], Any]]] = {
    "scenario": {
        "name": _string,
        "workspace": _ranged_vector(4, COORD_MAX),
        "dt": _ranged(0.0, 10.0, lo_open=True, unit="s"),
        "horizon": _ranged_int(1, 1_000_000),
        "goal_radius": _ranged(0.0, 100.0, lo_open=True, unit="m"),
    },
    "robots": {
        "v_max": _ranged(0.0, 100.0, lo_open=True, unit="m/s"),
        "omega_max": _ranged(0.0, 100.0, lo_open=True, unit="rad/s"),
        "radius": _ranged(0.0, 10.0, unit="m"),
    },
    "safety": {
        "d_min": _ranged(0.0, 100.0, unit="m"),
        "d_safe": _ranged(0.0, 100.0, unit="m"),
        "d_group": _ranged(0.0, COORD_MAX, unit="m"),
    },
    "formations": {
        "start": _ranged_vector(2, COORD_MAX),
        "goal": _ranged_vector(2, COORD_MAX),
        "shape": _string,
        "offsets": _offsets,
        "scale": _ranged(0.0, 1e3, lo_open=True),
        "heading": _ranged(-1e3, 1e3, unit="rad"),
        "name": _string,
    },
    "obstacles": {"center": _ranged_vector(2, COORD_MAX), "radius": _ranged(0.0, COORD_MAX, lo_open=True, unit="m")},
}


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
    scen = _section(ScenarioSection, data.get("scenario", {}), "scenario", CHECKS["scenario"])
    robots = _section(RobotsSection, data.get("robots", {}), "robots", CHECKS["robots"])
    safety = _section(SafetySection, data.get("safety", {}), "safety", CHECKS["safety"])
    raw_f = data.get("formations", [])
    if not isinstance(raw_f, list) or not raw_f:
        raise ConfigError("formations: expected at least one [[formations]] entry")
    if len(raw_f) > LIMITS["formations"]:
        raise ConfigError(f"formations: {len(raw_f)} entries, more than the limit of {LIMITS['formations']}")
    formations = tuple(
        _section(FormationSpec, f, f"formations[{i}]", CHECKS["formations"]) for i, f in enumerate(raw_f)
    )
    raw_o = data.get("obstacles", [])
    if not isinstance(raw_o, list):
        raise ConfigError("obstacles: expected a list of [[obstacles]] entries")
    if len(raw_o) > LIMITS["obstacles"]:
        raise ConfigError(f"obstacles: {len(raw_o)} entries, more than the limit of {LIMITS['obstacles']}")
    obstacles = tuple(_section(ObstacleSpec, o, f"obstacles[{i}]", CHECKS["obstacles"]) for i, o in enumerate(raw_o))
    cfg = ScenarioConfig(scen, robots, safety, formations, obstacles)
    validate_scenario(cfg)
    return cfg


def validate_scenario(cfg: ScenarioConfig) -> None:
    """Check the geometric consistency of a scenario.

    Refuses a shape that is both or neither given, then everything `validate_layout` refuses:
    an empty or inverted workspace, a template tighter than d_min, a start or goal outside the
    workspace, a robot starting within ``r_l + d_safe`` of an obstacle, two formations whose
    start centroids are closer than d_group or whose robots are closer than d_min, and two goals
    closer than d_group (the separation constraint would make success impossible).
    """
    templates = []
    for m, f in enumerate(cfg.formations):
        where = f"formations[{m}]"
        if (f.shape is None) == (f.offsets is None):
            raise ConfigError(f"{where}: give exactly one of 'shape' or 'offsets'")
        try:
            templates.append(f.template())
        except ConfigError as exc:
            raise ConfigError(f"{where}.{'shape' if f.shape is not None else 'offsets'}: {exc}") from None
    sf = cfg.safety
    validate_layout(
        templates,
        np.array([f.goal for f in cfg.formations], dtype=float).reshape(-1, 2),
        np.array([(*o.center, o.radius) for o in cfg.obstacles], dtype=float).reshape(-1, 3),
        cfg.scenario.workspace,
        d_min=sf.d_min,
        d_safe=sf.d_safe,
        d_group=sf.d_group,
        start=cfg.start_poses() if templates else None,
        centroids=np.array([f.start for f in cfg.formations], dtype=float).reshape(-1, 2),
        labels=[f.label(m) for m, f in enumerate(cfg.formations)],
    )


#: How `validate_layout` names the fields of a TOML scenario: ``{m}`` formation, ``{k}``
#: obstacle, ``{label}`` the formation's name, ``{rows}`` its robots' rows ``i0:i1``.
TOML_FIELDS: dict[str, str] = {
    "workspace": "scenario.workspace",
    "formation": "formations[{m}]",
    "template": "formations[{m}] ({label})",
    "goal": "formations[{m}].goal",
    "start": "formations[{m}].start",
    "obstacle": "obstacles[{k}]",
}


def validate_layout(
    templates: Sequence[np.ndarray],
    goals: np.ndarray,
    obstacles: np.ndarray,
    workspace: Sequence[float],
    *,
    d_min: float,
    d_safe: float,
    d_group: float,
    start: np.ndarray | None = None,
    centroids: np.ndarray | None = None,
    labels: Sequence[str] | None = None,
    names: Mapping[str, str] = TOML_FIELDS,
) -> None:
    """Check the geometry of one environment given as arrays (metres).

    Parameters
    ----------
    templates : sequence of ndarray, each (n_m, 2)
        The centred template of every formation, robots ordered formation by formation.
    goals : ndarray, shape (M, 2)
    obstacles : ndarray, shape (L, 3)
        ``[x, y, r]``.
    workspace : sequence of 4 floats
        ``[xmin, xmax, ymin, ymax]``.
    d_min, d_safe, d_group : float
        The safety distances.
    start : ndarray, shape (N, 3), optional
        Start poses; without them the start checks (obstacle margin, overlap) are skipped.
    centroids : ndarray, shape (M, 2), optional
        Start centroids (default: the mean of each formation's rows of ``start``).
    labels : sequence of str, optional
        Formation names used in messages (default ``formation{m}``).
    names : mapping of str to str
        Format strings naming the fields in messages (keys as `TOML_FIELDS`).

    Raises
    ------
    ConfigError
        At the first failed check, naming the field through ``names``.
    """
    ws = [float(v) for v in workspace]
    xmin, xmax, ymin, ymax = ws
    if not (xmin < xmax and ymin < ymax):
        raise ConfigError(f"{names['workspace']}: need xmin < xmax and ymin < ymax, got {ws}")
    sizes = [len(t) for t in templates]
    edges = np.cumsum([0, *sizes])
    group = np.repeat(np.arange(len(sizes)), sizes)
    labels = list(labels) if labels is not None else [f"formation{m}" for m in range(len(sizes))]
    if start is not None and centroids is None:
        centroids = np.array([start[edges[m] : edges[m + 1], :2].mean(axis=0) for m in range(len(sizes))])

    def name(kind: str, i: int) -> str:
        if kind == "obstacle":
            return names[kind].format(k=i)
        return names[kind].format(m=i, label=labels[i], rows=f"{edges[i]}:{edges[i + 1]}")

    def inside(p: Sequence[float]) -> bool:
        return xmin <= p[0] <= xmax and ymin <= p[1] <= ymax

    for m, offs in enumerate(templates):
        validate_template(offs, d_min, name=name("template", m))
        if not inside(goals[m]):
            raise ConfigError(f"{name('goal', m)}: {goals[m].tolist()} is outside the workspace {ws}")
        if centroids is not None and not inside(centroids[m]):
            raise ConfigError(f"{name('start', m)}: centroid {centroids[m].tolist()} is outside the workspace {ws}")
        # the formation at its goal, in any heading, covers the disc of its farthest slot
        reach = float(np.linalg.norm(offs, axis=1).max()) if len(offs) else 0.0
        g = goals[m]
        if min(g[0] - xmin, xmax - g[0], g[1] - ymin, ymax - g[1]) < reach:
            raise ConfigError(f"{name('goal', m)}: {g.tolist()} is closer than the formation's footprint "
                              f"({reach:.3f} m) to the edge of the workspace {ws}")
        for k, o in enumerate(obstacles):
            clear = math.dist(g, o[:2]) - o[2] - reach
            if clear < d_safe:
                raise ConfigError(f"{name('goal', m)}: {g.tolist()} puts the formation (footprint {reach:.3f} m) "
                                  f"{'inside' if clear < 0 else 'within the margin of'} {name('obstacle', k)} "
                                  f"(clearance {clear:.3f} m < d_safe = {d_safe} m)")
    if start is not None:
        for i, p in enumerate(start[:, :2]):
            if not inside(p):
                m = int(group[i])
                raise ConfigError(f"{name('start', m)}: robot {i - edges[m]} of '{labels[m]}' starts at "
                                  f"{[round(float(v), 3) for v in p]}, outside the workspace {ws}")
    if start is not None:
        for k, o in enumerate(obstacles):
            d = np.linalg.norm(start[:, :2] - o[:2], axis=1) - o[2]
            i = int(np.argmin(d))
            if d[i] < d_safe:
                m = int(group[i])
                raise ConfigError(
                    f"{name('start', m)}: robot {i - edges[m]} of '{labels[m]}' (robot {i}) starts {d[i]:.3f} m from "
                    f"the edge of {name('obstacle', k)}, inside its margin d_safe = {d_safe} m"
                )
    for a in range(len(sizes)):
        for b in range(a + 1, len(sizes)):
            dc = math.dist(centroids[a], centroids[b]) if centroids is not None else math.inf
            if dc < d_group:
                raise ConfigError(
                    f"{name('start', b)}: centroid {dc:.3f} m from {name('start', a)}, closer than "
                    f"d_group = {d_group} m (formations overlap)"
                )
            dg = math.dist(goals[a], goals[b])
            if dg < d_group:
                raise ConfigError(
                    f"{name('goal', b)}: {dg:.3f} m from {name('goal', a)}, closer than d_group = "
                    f"{d_group} m, so both cannot be reached"
                )
    if start is None:
        return
    d = np.linalg.norm(start[:, None, :2] - start[None, :, :2], axis=-1)
    d[group[:, None] == group[None, :]] = np.inf
    if np.isfinite(d).any() and d.min() < max(d_min, 1e-6):
        i, j = np.unravel_index(np.argmin(d), d.shape)
        raise ConfigError(f"{name('start', group[j])}: robot {j} overlaps robot {i} of {name('formation', group[i])}")


def load_scenario(source: str | Path) -> ScenarioConfig:
    """Load a scenario from a TOML path or a preset name (``paper``, ``random``, ``random:SEED``).

    Raises
    ------
    ConfigError
        For a missing file, invalid TOML, or any invalid field (named in the message).
    """
    from formctl.generators import PRESETS, random_scenario  # the presets build on this module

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
    size = path.stat().st_size
    if size > LIMITS["toml_bytes"]:
        raise ConfigError(f"{path}: {size} bytes, larger than the limit of {LIMITS['toml_bytes']} for a scenario file")
    try:
        raw = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (invalid byte at offset {exc.start}); TOML files are UTF-8") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        data = tomllib.loads(raw)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{path}: invalid TOML: arrays or tables nested too deeply") from None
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
