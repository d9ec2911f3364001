"""The compiled, batched `World` every pipeline stage reads.

`build_world` compiles scenarios (`formctl.scenario.ScenarioConfig`) that share a formation
set; `World.from_arrays` builds one from plain arrays with the same validation; `load_world`
takes a preset name or a TOML path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from formctl.errors import ConfigError
from formctl.formations import FormationSet, template
from formctl.scenario import (
    CHECKS,
    RobotsSection,
    SafetySection,
    ScenarioConfig,
    ScenarioSection,
    load_scenario,
    validate_layout,
)

__all__ = ["World", "build_world", "load_world"]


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

    @classmethod
    def from_arrays(
        cls,
        *,
        offsets: Sequence[Any],
        goals: Any,
        obstacles: Any = None,
        workspace: Sequence[float],
        dt: float,
        v_max: float,
        omega_max: float,
        robot_radius: float = RobotsSection.radius,
        d_min: float = SafetySection.d_min,
        d_safe: float = SafetySection.d_safe,
        d_group: float = SafetySection.d_group,
        goal_radius: float = ScenarioSection.goal_radius,
        horizon: int = ScenarioSection.horizon,
        start: Any = None,
        names: Sequence[str] | None = None,
        formation_names: Sequence[str] | None = None,
    ) -> World:
        """A `World` from plain arrays, validated like a TOML scenario (metres, seconds, radians).

        Robots are ordered formation by formation, in the order of ``offsets``. Geometry may
        carry a leading batch axis B (``goals`` ``(B, M, 2)``, ``obstacles`` ``(B, L, 3)``,
        ``start`` ``(B, N, 3)``); an input without it is shared by every environment.

        Parameters
        ----------
        offsets : sequence of array_like, each (n_m, 2)
            One template per formation (slot offsets in the formation frame; centred on their
            centroid, as TOML ``offsets`` are), or a shape name (triangle, square, x).
        goals : array_like, shape (M, 2) or (B, M, 2)
            Goal of every formation centroid.
        obstacles : array_like, shape (L, 3) or (B, L, 3), optional
            ``[x, y, r]`` of every circular obstacle (default: none).
        workspace : sequence of 4 floats
            ``(xmin, xmax, ymin, ymax)``.
        dt : float
            Step (s), > 0.
        v_max, omega_max : float
            Input bounds (m/s, rad/s), > 0.
        robot_radius, d_min, d_safe, d_group : float
            Body radius, robot separation, obstacle margin, centroid separation (m), >= 0.
        goal_radius : float
            Success radius (m), > 0.
        horizon : int
            Steps T, > 0.
        start : array_like, shape (N, 3) or (B, N, 3), optional
            Start poses ``[x, y, theta]``. Without them the start checks are skipped and
            `World.start` is NaN of shape ``(B, N, 3)``: `formctl.simulator.simulate` then
            refuses to run unless given ``start=``, while a stage reset with the caller's own
            poses (``law.reset(world, poses)``) works as usual.
        names : sequence of str, optional
            One name per environment (default: none).
        formation_names : sequence of str, optional
            One name per formation (default: the shape name, else ``formation{m}``).

        Raises
        ------
        ConfigError
            Naming the field: ``offsets[1]``, ``goals[0]``, ``start[3:7]`` (rows of formation 1),
            ``obstacles[2]``, ``dt``, ... for a wrong shape, a non-finite or out-of-range number,
            a template tighter than ``d_min``, a goal or start centroid outside the workspace,
            a start inside an obstacle margin, or formations closer than ``d_group``.
        """
        given = {"workspace": workspace, "dt": dt, "horizon": horizon, "goal_radius": goal_radius, "v_max": v_max,
                 "omega_max": omega_max, "robot_radius": robot_radius, "d_min": d_min, "d_safe": d_safe,
                 "d_group": d_group}
        sections: dict[str, dict[str, Any]] = {"scenario": {"name": ""}, "robots": {}, "safety": {}}
        for key, (sec, name) in _KEYWORDS.items():
            sections[sec][name] = CHECKS[sec][name](_plain(given[key]), key)
        ref = ScenarioConfig(ScenarioSection(**sections["scenario"]), RobotsSection(**sections["robots"]),
                             SafetySection(**sections["safety"]))
        templates = _templates(offsets)
        labels = _labels(formation_names, offsets, len(templates))
        n = sum(len(t) for t in templates)
        arrays = {
            "goals": _array(goals, (len(templates), 2), "goals"),
            "obstacles": _array(np.zeros((0, 3)) if obstacles is None else obstacles, (None, 3), "obstacles"),
            "start": _array(np.full((n, 3), np.nan) if start is None else start, (n, 3), "start", finite=start is not None),
        }
        batch = _batch(arrays, names)
        goals_b, obstacles_b, start_b = (np.repeat(a, batch // len(a), axis=0) for a, _ in arrays.values())
        sf = ref.safety
        for b in range(batch):
            for k, r in enumerate(obstacles_b[b, :, 2]):
                CHECKS["obstacles"]["radius"](float(r), f"{_prefix('obstacles', b, arrays)}[{k}][2]")
            fields = {
                "workspace": "workspace",
                "template": "offsets[{m}]",
                "goal": _prefix("goals", b, arrays) + "[{m}]",
                "start": _prefix("start", b, arrays) + "[{rows}]",
                "formation": _prefix("start", b, arrays) + "[{rows}]",
                "obstacle": _prefix("obstacles", b, arrays) + "[{k}]",
            }
            validate_layout(templates, goals_b[b], obstacles_b[b], ref.scenario.workspace, d_min=sf.d_min,
                            d_safe=sf.d_safe, d_group=sf.d_group, start=None if start is None else start_b[b],
                            labels=labels, names=fields)
        fs = FormationSet.from_templates(templates, labels)
        return _compile(fs, goals_b, obstacles_b, start_b, ref, tuple(names) if names is not None else ())


def build_world(configs: ScenarioConfig | Sequence[ScenarioConfig]) -> World:
    """Compile one or several scenarios (``configs``, one per environment) into a batched `World`.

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
    return _compile(fs, goals, obstacles, start, ref, tuple(c.scenario.name for c in cfgs))


#: ``World.from_arrays`` keyword -> (section, key) of the scenario field it stands for.
_KEYWORDS = {
    "dt": ("scenario", "dt"),
    "v_max": ("robots", "v_max"),
    "omega_max": ("robots", "omega_max"),
    "robot_radius": ("robots", "radius"),
    "d_min": ("safety", "d_min"),
    "d_safe": ("safety", "d_safe"),
    "d_group": ("safety", "d_group"),
    "goal_radius": ("scenario", "goal_radius"),
    "horizon": ("scenario", "horizon"),
    "workspace": ("scenario", "workspace"),
}


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists, for the scenario checks."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value.item() if isinstance(value, np.generic) else value


def _templates(offsets: Any) -> list[np.ndarray]:
    if isinstance(offsets, str) or not isinstance(offsets, (Sequence, np.ndarray)) or len(offsets) == 0:
        raise ConfigError(f"offsets: expected a non-empty list of (n_m, 2) templates, one per formation, got {offsets!r}")
    out = []
    for m, t in enumerate(offsets):
        try:
            out.append(template(t))
        except ConfigError as exc:
            raise ConfigError(f"offsets[{m}]: {exc}") from None
        except (TypeError, ValueError):
            raise ConfigError(f"offsets[{m}]: expected an (n, 2) array of numbers, got {t!r}") from None
    return out


def _labels(formation_names: Sequence[str] | None, offsets: Sequence[Any], m: int) -> list[str]:
    if formation_names is None:
        return [t if isinstance(t, str) else f"formation{i}" for i, t in enumerate(offsets)]
    labels = list(formation_names)
    if len(labels) != m or not all(isinstance(s, str) for s in labels):
        raise ConfigError(f"formation_names: expected {m} strings, got {formation_names!r}")
    return labels


def _array(value: Any, shape: tuple[int | None, ...], where: str, finite: bool = True) -> tuple[np.ndarray, bool]:
    """``value`` as a float array with a batch axis, and whether it came with one (``finite``: refuse NaN, inf)."""
    dims = ", ".join("L" if s is None else str(s) for s in shape)
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected an array of shape ({dims}), got {value!r}") from None
    if a.ndim == 1 and a.size == 0 and shape[0] is None:
        a = a.reshape(0, *shape[1:])
    batched = a.ndim == len(shape) + 1
    if a.ndim not in (len(shape), len(shape) + 1) or any(
        s is not None and s != k for s, k in zip(shape, a.shape[batched:])
    ):
        raise ConfigError(f"{where}: expected shape ({dims}) or (B, {dims}), got {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if finite and len(bad):
        idx = "".join(f"[{i}]" for i in bad[0])
        raise ConfigError(f"{where}{idx}: expected a finite number, got {a[tuple(bad[0])]}")
    return (a if batched else a[None]), batched


def _batch(arrays: Mapping[str, tuple[np.ndarray, bool]], names: Sequence[str] | None) -> int:
    sizes = {key: len(a) for key, (a, batched) in arrays.items() if batched}
    if len(set(sizes.values())) > 1:
        raise ConfigError("batch sizes differ: " + ", ".join(f"{k} has {b}" for k, b in sizes.items()))
    batch = next(iter(sizes.values()), 1)
    if batch < 1:
        raise ConfigError(f"{next(iter(sizes))}: the batch axis is empty")
    if names is not None and (len(names) != batch or not all(isinstance(s, str) for s in names)):
        raise ConfigError(f"names: expected {batch} strings (one per environment), got {names!r}")
    return batch


def _prefix(key: str, b: int, arrays: Mapping[str, tuple[np.ndarray, bool]]) -> str:
    """``key`` for environment ``b`` of a batched input, ``key[b]``; ``key`` for a shared one."""
    return f"{key}[{b}]" if arrays[key][1] else key


def _compile(
    fs: FormationSet, goals: np.ndarray, obstacles: np.ndarray, start: np.ndarray, ref: ScenarioConfig,
    names: tuple[str, ...],
) -> World:
    """The `World` of validated arrays and the scalar sections of ``ref``."""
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
        names=names,
    )


def load_world(scenario: str | Path) -> World:
    """The `World` of a preset name (``paper``, ``random``, ``random:SEED``) or a TOML path.

    The same world the CLI builds for one episode: ``build_world(load_scenario(scenario))``.

    Raises
    ------
    ConfigError
        As `formctl.scenario.load_scenario`.
    """
    return build_world(load_scenario(scenario))
