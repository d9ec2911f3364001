"""Run a sweep: every cell an `evaluate` run folder, through the executor, then one table and a figure.

Layout of ``out``::

    spec.json                       the validated spec
    cells/<point>/<scenario>/<condition>/seed_<s>/   episode_###.npz + metrics.json per cell
    cells.json                      every cell's status (done / reused / failed, error, seconds)
    sweep.csv, sweep.json, sweep.md one row per (point, scenario, condition), 95 % CIs
    sweep.png                       bar charts with CI whiskers

Resume: a cell whose ``metrics.json`` is complete with the same config is reused without being
dispatched; an unfinished one resumes from its finished episodes; a failed one is retried.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from formctl.analysis.tables import Row, write_table
from formctl.io import atomic_write_text
from formctl.sweep.cells import cell_config, evaluate_cell, finished_episodes
from formctl.sweep.executor import Cell, CellResult, run_cells
from formctl.sweep.spec import SweepSpec

__all__ = ["SweepCell", "sweep_cells", "run_sweep", "plot_sweep"]


@dataclass(frozen=True)
class SweepCell:
    """One cell of a sweep: a grid point on one scenario, condition and seed block."""

    key: str
    point: str
    scenario: str
    condition: str
    seed: int
    cell: Cell


#: Rough relative cost of a stage per robot-step (measured orders of magnitude on one core).
_GUIDANCE_COST = {"paper": 1.0, "virtual": 1.5, "nmpc": 30.0}


def cell_cost(pipeline: Any, spec: SweepSpec) -> float:
    """A rough relative run time of one cell, for scheduling only: episodes x horizon x stage costs."""
    cost = float(spec.episodes * (spec.horizon or 640)) * _GUIDANCE_COST.get(pipeline.guidance, 1.0)
    if pipeline.filter != "none":
        cost *= 4.0
    if pipeline.controller is not None:
        cost *= 3.0
    return cost


def sweep_cells(spec: SweepSpec, out: Path, *, overwrite: bool = False) -> list[SweepCell]:
    """The cells of ``spec`` with their folders below ``out / "cells"``.

    Parameters
    ----------
    spec : SweepSpec
    out : Path
        The sweep's output folder.
    overwrite : bool
        Re-run finished cells too.
    """
    cells = []
    for point in spec.points():
        for label, source in spec.scenarios:
            for cond in spec.conditions:
                pspec = replace(point.spec, noise=cond == "disturbed").as_dict()
                for s in spec.seeds:
                    key = f"{point.folder}/{label}/{cond}/seed_{s}"
                    kwargs = {"folder": str(out / "cells" / key), "spec": pspec, "scenario": source,
                              "episodes": spec.episodes, "seed": int(s), "horizon": spec.horizon,
                              "batch": spec.batch, "overwrite": overwrite}
                    cells.append(SweepCell(key, point.name, label, cond, int(s),
                                           Cell(key, evaluate_cell, kwargs, cost=cell_cost(point.spec, spec))))
    return cells


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run every unfinished cell of ``spec``, then write the combined table and figure into ``out``.

    Parameters
    ----------
    spec : SweepSpec
    out : path
        Output folder (see the module docstring for its layout).
    backend, workers, address
        As in `formctl.sweep.executor.run_cells`.
    overwrite : bool
        Re-run finished cells.
    progress : bool
        Progress bar over cells.
    log : callable
        Status lines (failed cells, what was reused).

    Returns
    -------
    dict
        ``rows`` (`Row` list), ``results`` (`CellResult` by key), ``table`` (the JSON document),
        ``failed`` (keys), ``reused`` (count).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "spec.json", json.dumps(spec.as_dict(), indent=2) + "\n")
    t0 = time.perf_counter()
    cells = sweep_cells(spec, out, overwrite=overwrite)
    results: dict[str, CellResult] = {}
    reused: set[str] = set()
    todo = []
    for c in cells:
        kw = c.cell.kwargs
        eps = None if overwrite else finished_episodes(
            kw["folder"], cell_config(kw["spec"], kw["scenario"], kw["episodes"], kw["seed"], kw["horizon"]))
        if eps is None:
            todo.append(c.cell)
        else:
            results[c.key] = CellResult(c.key, eps)
            reused.add(c.key)
    if reused:
        log(f"sweep: {len(reused)} of {len(cells)} cells already finished in {out}, reused")
    results.update(run_cells(todo, backend=backend, workers=workers, address=address, progress=progress, log=log,
                             desc="sweep"))
    wall = time.perf_counter() - t0

    rows: list[Row] = []
    status = []
    by_row: dict[tuple[str, str, str], list[SweepCell]] = {}
    for c in cells:
        by_row.setdefault((c.point, c.scenario, c.condition), []).append(c)
        r = results[c.key]
        status.append({"key": c.key, "point": c.point, "scenario": c.scenario, "condition": c.condition,
                       "seed": c.seed, "status": "reused" if c.key in reused else "done" if r.ok else "failed",
                       "error": r.error, "wall_s": round(r.wall_s, 3), "cpu_s": round(r.cpu_s, 3)})
    for (point, scenario, cond), group in by_row.items():
        row = Row(name=f"{point} @ {scenario}", condition=cond, spec=group[0].cell.kwargs["spec"])
        bad = [c for c in group if not results[c.key].ok]
        if bad:
            row.skipped = f"failed ({bad[0].key.rsplit('/', 1)[-1]}): {results[bad[0].key].error}"
        else:
            for c in group:
                row.episodes.extend({**e, "file": f"cells/{c.key}/{e['file']}"} for e in results[c.key].value)
        row.wall_time = sum(results[c.key].wall_s for c in group)
        rows.append(row)
    failed = [c.key for c in cells if not results[c.key].ok]
    atomic_write_text(out / "cells.json", json.dumps({"cells": status, "failed": failed}, indent=2) + "\n")
    meta = {"sweep": spec.as_dict(), "cells": len(cells), "reused": len(reused), "failed": failed,
            "backend": backend, "wall_time_s": wall}
    doc = write_table(out, "sweep", rows, (), meta)
    if any(not r.skipped and r.episodes for r in rows):
        plot_sweep(rows, out / "sweep.png")
    return {"rows": rows, "results": results, "table": doc, "failed": failed, "reused": len(reused)}


def plot_sweep(rows: list[Row], path: Path,
               keys: tuple[str, ...] = ("success", "formation_error", "collisions", "safety_violations")) -> Path:
    """Horizontal bars per figure: one line per (grid point, scenario), coloured by condition, 95 % CI whiskers.

    Parameters
    ----------
    rows : list of Row
        The sweep's rows (failed ones are left out).
    path : Path
        PNG to write.
    keys : tuple of str
        Figures of `formctl.analysis.tables.FIGURES`, one panel each.
    """

    from formctl.analysis.plots import COLORS, _save, ci_bars, plt
    from formctl.analysis.tables import FIGURES

    titles = {k: (t, sc) for k, t, sc, _ in FIGURES}
    live = [r for r in rows if not r.skipped and r.episodes]
    names = list(dict.fromkeys(r.name for r in live))
    conds = list(dict.fromkeys(r.condition for r in live))
    height = 0.8 / max(len(conds), 1)
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys) + 3.0, 0.5 + 0.32 * len(names) * max(len(conds), 1)),
                             dpi=110, squeeze=False, sharey=True)
    for ax, key in zip(axes[0], keys):
        title, scale = titles[key]
        for j, cond in enumerate(conds):
            ys, ms, lo, hi = ci_bars(live, names, cond, key, scale, j - (len(conds) - 1) / 2, height)
            ax.barh(ys, ms, height, xerr=[lo, hi], capsize=2, color=COLORS[j % len(COLORS)], label=cond)
        ax.set_yticks(range(len(names)))
        ax.set_yticklabels(names, fontsize=8)
        ax.set_title(title, fontsize=10)
        right = ax.get_xlim()[1]
        ax.set_xlim(0.0, right if right > 0 else 1.0)
        ax.grid(axis="x", alpha=0.3)
    axes[0][0].invert_yaxis()  # shared y: once inverts every panel (first grid point on top)
    axes[0][0].legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _save(fig, path)
