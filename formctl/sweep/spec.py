"""The sweep spec (TOML): a grid over `PipelineSpec` fields x scenarios x seed blocks x conditions.

```toml
[sweep]
scenarios = ["paper", "random"]      # presets, TOML paths (relative to this file), random
episodes = 3                         # episodes per seed block
seeds = [0]                          # seed blocks: block s runs episode seeds s, s+1, ...
conditions = ["nominal", "disturbed"]
horizon = 200                        # optional: steps per episode (default: the scenario's)
batch = 50                           # optional: environments simulated at once

[base]                               # optional: fixed PipelineSpec fields
controller = "random"

[grid]                               # any PipelineSpec field; the product is swept
guidance = ["paper", "virtual"]
filter = ["none", "central"]
```

Every key is checked on load: an unknown key, a wrong type or a grid point that is not a valid
`PipelineSpec` raises `ConfigError` naming it.
"""

from __future__ import annotations

import itertools
import re
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from formctl.builder import PipelineSpec
from formctl.errors import ConfigError

__all__ = ["CONDITIONS", "SweepSpec", "GridPoint", "load_sweep", "parse_sweep"]

CONDITIONS = ("nominal", "disturbed")
_SECTIONS = ("sweep", "base", "grid")
_SWEEP_KEYS = ("scenarios", "episodes", "seeds", "conditions", "horizon", "batch")
#: PipelineSpec fields a spec may set (``noise`` is set by the conditions).
SPEC_FIELDS = tuple(f.name for f in fields(PipelineSpec) if f.name != "noise")
_OPTIONAL = ("controller", "solver")  # "none" means None for these


@dataclass(frozen=True)
class GridPoint:
    """One point of the grid: its name, folder name and pipeline (noise off; conditions set it)."""

    name: str
    folder: str
    spec: PipelineSpec


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep.

    Attributes
    ----------
    scenarios : tuple of (label, source)
        ``source`` is what `formctl.evaluation.scenario_configs` takes; ``label`` names its folder.
    episodes : int
    seeds : tuple of int
    conditions : tuple of str
    horizon, batch : int or None, int
    base : PipelineSpec
    grid : dict of field -> tuple of values
    """

    scenarios: tuple[tuple[str, str], ...]
    episodes: int
    seeds: tuple[int, ...]
    conditions: tuple[str, ...]
    horizon: int | None
    batch: int
    base: PipelineSpec
    grid: dict[str, tuple[Any, ...]]

    def points(self) -> list[GridPoint]:
        """The grid's product, in spec order (the last field varies fastest)."""
        keys = list(self.grid)
        out = []
        for values in itertools.product(*(self.grid[k] for k in keys)):
            spec = replace(self.base, **dict(zip(keys, values)))
            varied = [(k, v) for k, v in zip(keys, values) if len(self.grid[k]) > 1]  # names show what varies
            name = ",".join(f"{k}={_text(v)}" for k, v in varied) or "base"
            folder = "_".join(f"{k}-{_slug(_text(v))}" for k, v in zip(keys, values)) or "base"
            out.append(GridPoint(name, folder, spec))
        return out

    def cell_count(self) -> int:
        """Cells of the sweep: grid points x scenarios x conditions x seed blocks."""
        return len(self.points()) * len(self.scenarios) * len(self.conditions) * len(self.seeds)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (written next to the results)."""
        return {"scenarios": [list(s) for s in self.scenarios], "episodes": self.episodes, "seeds": list(self.seeds),
                "conditions": list(self.conditions), "horizon": self.horizon, "batch": self.batch,
                "base": self.base.as_dict(), "grid": {k: list(v) for k, v in self.grid.items()}}


def _text(v: Any) -> str:
    return "none" if v is None else str(v).lower() if isinstance(v, bool) else str(v)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-") or "x"


def _field_value(where: str, key: str, value: Any) -> Any:
    default = getattr(PipelineSpec(), key)
    if key in _OPTIONAL and isinstance(value, str) and value.lower() == "none":
        return None
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    else:
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(f"{where}.{key}: expected {type(default).__name__ if default is not None else 'str'}, "
                          f"got {value!r}")
    return value


def parse_sweep(data: dict[str, Any], *, source: str = "sweep spec", root: Path | None = None) -> SweepSpec:
    """Validate a sweep spec already read from TOML; relative scenario paths resolve against ``root``.

    Parameters
    ----------
    data : dict
        The TOML document.
    source : str
        Named in error messages.
    root : Path, optional
        Folder of the spec file (default: the working directory).

    Raises
    ------
    ConfigError
        Naming the first bad key or value.
    """
    for key in data:
        if key not in _SECTIONS:
            raise ConfigError(f"{source}: {key}: unknown section (choose from {', '.join(_SECTIONS)})")
    sweep = data.get("sweep")
    if not isinstance(sweep, dict):
        raise ConfigError(f"{source}: needs a [sweep] section")
    for key in sweep:
        if key not in _SWEEP_KEYS:
            raise ConfigError(f"{source}: sweep.{key}: unknown key (choose from {', '.join(_SWEEP_KEYS)})")

    def ints(key: str, default: Any) -> Any:
        v = sweep.get(key, default)
        if isinstance(v, list):
            if not v or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                raise ConfigError(f"{source}: sweep.{key}: expected a non-empty list of integers, got {v!r}")
            return tuple(v)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
            raise ConfigError(f"{source}: sweep.{key}: expected an integer >= 1, got {v!r}")
        return v

    episodes = ints("episodes", None)
    if episodes is None:
        raise ConfigError(f"{source}: sweep.episodes: required (episodes per seed block)")
    seeds = sweep.get("seeds", [0])
    if not isinstance(seeds, list):
        raise ConfigError(f"{source}: sweep.seeds: expected a list of integers, got {seeds!r}")
    seeds = ints("seeds", [0])
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{source}: sweep.seeds: repeated seed block")
    horizon = ints("horizon", None)
    batch = ints("batch", 50)
    conditions = sweep.get("conditions", ["nominal"])
    if not isinstance(conditions, list) or not conditions:
        raise ConfigError(f"{source}: sweep.conditions: expected a non-empty list, got {conditions!r}")
    for c in conditions:
        if c not in CONDITIONS:
            raise ConfigError(f"{source}: sweep.conditions: unknown condition {c!r}; choose from {', '.join(CONDITIONS)}")
    if len(set(conditions)) != len(conditions):
        raise ConfigError(f"{source}: sweep.conditions: repeated condition")
    scenarios = sweep.get("scenarios", ["random"])
    if not isinstance(scenarios, list) or not scenarios or not all(isinstance(s, str) for s in scenarios):
        raise ConfigError(f"{source}: sweep.scenarios: expected a non-empty list of strings, got {scenarios!r}")
    scen = _scenarios(scenarios, source, root or Path.cwd())

    base_data = data.get("base", {})
    grid_data = data.get("grid", {})
    for sect, table in (("base", base_data), ("grid", grid_data)):
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{sect}] must be a table")
        for key in table:
            if key == "noise":
                raise ConfigError(f"{source}: {sect}.noise: set by sweep.conditions (nominal, disturbed), not here")
            if key not in SPEC_FIELDS:
                raise ConfigError(f"{source}: {sect}.{key}: unknown key (a PipelineSpec field: {', '.join(SPEC_FIELDS)})")
    try:
        base = PipelineSpec(**{k: _field_value(f"{source}: base", k, v) for k, v in base_data.items()})
    except ConfigError as exc:
        raise ConfigError(f"{source}: base: {exc}") from None
    grid: dict[str, tuple[Any, ...]] = {}
    for key, values in grid_data.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{source}: grid.{key}: expected a non-empty list, got {values!r}")
        vals = tuple(_field_value(f"{source}: grid", key, v) for v in values)
        if len(set(vals)) != len(vals):
            raise ConfigError(f"{source}: grid.{key}: repeated value")
        grid[key] = vals
    spec = SweepSpec(scen, episodes, tuple(seeds), tuple(conditions), horizon, batch, base, grid)
    for key, vals in grid.items():  # a value invalid whatever it is combined with: name its field
        others = [k for k in grid if k != key]
        for v in vals:
            first: ConfigError | None = None
            for combo in itertools.product(*(grid[k] for k in others)):
                try:
                    replace(base, **{key: v}, **dict(zip(others, combo)))
                    break
                except ConfigError as exc:
                    first = first or exc
            else:
                raise ConfigError(f"{source}: grid.{key}: {first}") from None
    try:
        spec.points()
    except ConfigError as exc:
        raise ConfigError(f"{source}: grid: {exc}") from None
    return spec


def _scenarios(items: list[str], source: str, root: Path) -> tuple[tuple[str, str], ...]:
    from formctl.generators import PRESETS
    from formctl.scenario import load_scenario

    out: list[tuple[str, str]] = []
    labels: set[str] = set()
    for item in items:
        if item == "random" or item in PRESETS:
            src, label = item, item
        else:
            path = Path(item)
            if not path.is_absolute() and not path.exists() and (root / path).exists():
                path = root / path
            src, label = str(path), _slug(path.stem)
        try:
            load_scenario(src) if src != "random" else None
        except ConfigError as exc:
            raise ConfigError(f"{source}: sweep.scenarios: {exc}") from None
        base, i = label, 2
        while label in labels:
            label, i = f"{base}-{i}", i + 1
        labels.add(label)
        out.append((label, src))
    return tuple(out)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate the sweep spec at ``path`` (see the module docstring for the format).

    Parameters
    ----------
    path : path
        The TOML file.

    Raises
    ------
    ConfigError
        Missing file, invalid TOML, or a bad key or value (named).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such sweep spec")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return parse_sweep(data, source=str(path), root=path.parent)
