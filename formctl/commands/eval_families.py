"""``formctl eval TARGET --families NAMES|all``: per-family evaluation in one command, with 95 % CIs.

TARGET is one controller, checkpoint or guidance law, or a comma list of them
(``residual-td3,residual-ddpg``). Each is evaluated on every family named by ``--families``
(`formctl.families`; default sizes unless ``NAME:SIZE``), ``--episodes`` episodes per family
(episode ``i`` draws the family with seed ``--seed + i``), under each condition of
``--conditions``; with ``--baseline guidance`` (the default) the guidance law alone
(``--guidance``, no residual) is evaluated too. Every (family, condition, controller) is one
resumable run folder ``OUT/<family>-<size>/<condition>/<controller>/`` and one executor cell
(`formctl.sweep.cells.evaluate_cell`: ``--backend``, ``--workers``); a finished folder is reused
without being dispatched, an unfinished one resumes from its finished episodes. The table
(`formctl.analysis.family_table`) goes to ``OUT/families.csv``, ``families.json`` and
``families.md``.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from formctl.analysis.family_table import Column, FamilyRow, FamilyTable
from formctl.analysis.tables import Row
from formctl.builder import PipelineSpec, build_pipeline
from formctl.commands.backend import executor_kwargs
from formctl.commands.common import CONDITIONS, parse_conditions
from formctl.errors import ConfigError
from formctl.families import DEFAULT_SIZES, FAMILIES, parse_families
from formctl.registry import GUIDANCE
from formctl.sweep.cells import cell_config, evaluate_cell, finished_episodes
from formctl.sweep.executor import Cell, CellResult, raise_failures, run_cells

__all__ = ["add_family_args", "split_targets", "family_columns", "run_families", "main"]

BASELINES = ("guidance", "none")


def add_family_args(p: argparse.ArgumentParser) -> None:
    """Register ``--families --baseline --conditions`` on the ``eval`` parser."""
    p.add_argument("--families", default=None, metavar="NAMES",
                   help="evaluate on scenario families instead of --scenario: 'all' or a comma list of NAME[:SIZE] "
                        f"({', '.join(FAMILIES)}); writes OUT/families.csv, .json and .md (95 %% CIs)")
    p.add_argument("--baseline", default="guidance", choices=BASELINES,
                   help="with --families: also evaluate the --guidance law alone (guidance) or not (none)")
    p.add_argument("--conditions", default=None,
                   help=f"with --families: comma list of {', '.join(CONDITIONS)} "
                        "(unset: nominal, or disturbed with --noise)")


def split_targets(target: str) -> list[str]:
    """The controllers of TARGET: the path itself when it names a file, else its comma-separated entries."""
    if Path(target).exists():
        return [target]
    names = list(dict.fromkeys(t.strip() for t in target.split(",") if t.strip()))
    if not names:
        raise ConfigError("TARGET: name a checkpoint, a controller or a guidance law")
    return names


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.") or "target"


def family_columns(args: argparse.Namespace) -> list[Column]:
    """The table's controllers: the baseline (the guidance law alone) first, then TARGET's entries.

    The baseline is left out with ``--baseline none``, when no entry has a residual, or when
    TARGET already names that guidance law. Guidance-law entries run without a corrector;
    every other entry is a corrector over ``--guidance``. Every column shares the pipeline flags.
    """
    names = split_targets(args.target)
    if args.baseline == "guidance" and any(n not in GUIDANCE for n in names) and args.guidance not in names:
        names = [args.guidance, *names]
    base = PipelineSpec(guidance=args.guidance, filter=args.filter, solver=args.solver, projection=args.projection,
                        alpha=args.alpha, gate=args.gate)
    cols: list[Column] = []
    keys: set[str] = set()
    for name in names:
        if name in GUIDANCE:
            spec, key, title = replace(base, guidance=name), name, f"{name} guidance alone"
        else:
            shown = Path(name).name if Path(name).exists() else name
            spec, key, title = replace(base, controller=name), _slug(shown), f"+ {shown}"
        k, i = key, 2
        while k in keys:
            k, i = f"{key}-{i}", i + 1
        keys.add(k)
        cols.append(Column(k, title, spec.as_dict()))
    return cols


def _conditions(args: argparse.Namespace) -> list[str]:
    if args.conditions is None:
        return ["disturbed" if args.noise else "nominal"]
    if args.noise:
        raise ConfigError("--noise: with --conditions, name the conditions there (e.g. --conditions nominal,disturbed)")
    return parse_conditions(args.conditions)


def _cost(spec: dict[str, Any], size: int, episodes: int) -> float:
    """A rough relative run time (scheduling only): bigger families, residuals and filters cost more."""
    return episodes * size * (3.0 if spec["controller"] else 1.0) * (4.0 if spec["filter"] != "none" else 1.0) * (
        30.0 if spec["guidance"] == "nmpc" else 1.0)


def run_families(args: argparse.Namespace) -> tuple[FamilyTable, dict[str, CellResult]]:
    """Run (or resume) every cell of the per-family evaluation and write the table into ``args.out``.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed ``eval`` flags (``families``, ``target``, ``baseline``, ``conditions``, the
        pipeline, episode and backend flags, ``horizon``).

    Returns
    -------
    (FamilyTable, dict)
        The table (already written) and the cells' results keyed by folder (relative to ``out``).
    """
    if args.mismatch is not None:
        raise ConfigError("--mismatch: not available with --families (its conditions are nominal and disturbed)")
    families = parse_families(args.families, flag="--families")
    conds = _conditions(args)
    columns = family_columns(args)
    for col in columns:  # a bad controller or option fails here, before any cell runs
        build_pipeline(PipelineSpec(**col.spec))
    out = Path(args.out)
    t0 = time.perf_counter()
    rows: list[FamilyRow] = []
    keys: list[str] = []
    todo: list[Cell] = []
    results: dict[str, CellResult] = {}  # finished cells are reused, never dispatched
    for name, size in families:
        n = DEFAULT_SIZES[name] if size is None else size
        source = f"family:{name}:{n}"
        for cond in conds:
            row = FamilyRow(name, n, cond)
            for col in columns:
                folder = f"{name}-{n}/{cond}/{col.key}"
                spec = {**col.spec, "noise": cond == "disturbed"}
                kwargs = {"folder": str(out / folder), "spec": spec, "scenario": source, "episodes": args.episodes,
                          "seed": int(args.seed), "horizon": args.horizon, "batch": args.batch,
                          "overwrite": args.overwrite}
                eps = None if args.overwrite else finished_episodes(
                    out / folder, cell_config(spec, source, args.episodes, int(args.seed), args.horizon))
                keys.append(folder)
                if eps is not None:
                    results[folder] = CellResult(folder, eps)
                else:
                    todo.append(Cell(folder, evaluate_cell, kwargs, cost=_cost(spec, n, args.episodes)))
                row.cells[col.key] = Row(name=col.key, condition=cond, spec=spec)
                row.folders[col.key] = folder
            rows.append(row)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr)

    if results:
        log(f"eval --families: {len(results)} of {len(keys)} cells already finished in {out}, reused")
    results.update(run_cells(todo, progress=not args.no_progress, desc="families", log=log, **executor_kwargs(args)))
    for row in rows:
        for key, folder in row.folders.items():
            res, cell = results[folder], row.cells[key]
            cell.wall_time = res.wall_s
            if res.ok:
                cell.episodes = [{**e, "file": f"{folder}/{e['file']}"} for e in res.value]
            else:
                cell.skipped = res.error
    failed = [k for k, r in results.items() if not r.ok]
    meta = {"target": args.target, "guidance": args.guidance, "families": [f"{r}:{DEFAULT_SIZES[r] if s is None else s}"
                                                                           for r, s in families],
            "conditions": conds, "episodes_per_family": args.episodes, "seed": int(args.seed),
            "horizon": args.horizon, "cells": len(keys), "reused": len(keys) - len(todo), "failed": failed,
            "wall_time_s": round(time.perf_counter() - t0, 3)}
    baseline = columns[0].key if args.baseline == "guidance" and columns[0].spec["controller"] is None \
        and any(c.spec["controller"] is not None for c in columns[1:]) else None
    table = FamilyTable(columns, rows, with_violations=args.filter != "none", meta=meta, baseline=baseline)
    table.write(out, "families")
    return table, {k: results[k] for k in keys}


def main(args: argparse.Namespace) -> int:
    """``formctl eval ... --families``: run, print the Markdown table, write the files; failed cells exit 1."""
    table, results = run_families(args)
    print(table.markdown())
    if table.baseline is not None:
        print("\n" + table.paired_markdown())
        print("\n" + table.regret_markdown())
    out = Path(args.out)
    print(f"wrote {out / 'families.md'}, families.csv and families.json ({len(results)} cells, "
          f"{table.meta['reused']} reused)")
    raise_failures(results, "eval --families")
    return 0
