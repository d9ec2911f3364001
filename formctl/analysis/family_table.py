"""The per-family evaluation table: one row per (family, condition), one column per controller.

Each cell holds the episodes of one evaluation run folder and shows
``success % [95 % CI] / time to goal s / collisions per episode`` (and safety-margin violations
per episode when a safety filter is on). The statistics are those of
`formctl.analysis.tables.episode_stats`: a Wilson score interval for the success rate, a
Student t interval of the mean otherwise, time to goal over successful episodes only. The table
is written as ``<stem>.csv`` (wide: a block of columns per controller), ``<stem>.json`` (every
figure of `formctl.analysis.tables.FIGURES` per cell) and ``<stem>.md``.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formctl.analysis.tables import Row, Stat, _stat
from formctl.io import atomic_write_text

__all__ = ["Column", "FamilyRow", "FamilyTable", "CELL_FIGURES", "cell_text", "PairedTime", "paired_time_to_goal",
           "paired_difference", "REGRET_CHECKS", "RegretCheck"]

#: The figures of a cell, in order (keys of `formctl.analysis.tables.FIGURES`); the last only with a filter.
CELL_FIGURES = ("success", "time_to_goal", "collisions", "safety_violations")


@dataclass(frozen=True)
class Column:
    """One controller of the table.

    Attributes
    ----------
    key : str
        Short name (the cell folders' last component, the CSV prefix).
    title : str
        Header of the column (``paper guidance alone``, ``+ residual-td3``).
    spec : dict
        Its `formctl.builder.PipelineSpec` as a dict (nominal; each condition sets ``noise``).
    """

    key: str
    title: str
    spec: dict[str, Any]


@dataclass
class FamilyRow:
    """One (family, condition) line of the table.

    Attributes
    ----------
    family : str
        Family name (a key of `formctl.families.FAMILIES`).
    size : int
        Formations per scenario.
    condition : str
        ``nominal`` or ``disturbed``.
    cells : dict of str -> Row
        Column key -> the cell's episodes (`Row.skipped` holds the error of a failed cell).
    folders : dict of str -> str
        Column key -> the cell's run folder, relative to the table's folder.
    """

    family: str
    size: int
    condition: str
    cells: dict[str, Row] = field(default_factory=dict)
    folders: dict[str, str] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``family (size)``."""
        return f"{self.family} ({self.size})"


def _num(s: Stat, scale: float, dec: int) -> str:
    return "-" if s.n == 0 or not np.isfinite(s.mean) else f"{s.mean * scale:.{dec}f}"


def cell_text(row: Row, with_violations: bool = False) -> str:
    """``success % [95 % CI] / time to goal s / collisions per episode`` of one cell.

    Parameters
    ----------
    row : Row
        The cell's episodes (a failed cell reads ``failed: <error>``).
    with_violations : bool
        Append ``/ <safety-margin violations per episode> viol.`` (a filter is on).
    """
    if row.skipped:
        return f"failed: {row.skipped}"
    if not row.episodes:
        return "-"
    st = row.stats()
    s = st["success"]
    txt = f"{100 * s.mean:.1f} [{100 * s.lo:.1f}, {100 * s.hi:.1f}]"
    ttg = _num(st["time_to_goal"], 1.0, 1)
    txt += f" / {ttg} s" if ttg != "-" else " / -"
    txt += f" / {_num(st['collisions'], 1.0, 2)}"
    if with_violations:
        txt += f" / {_num(st['safety_violations'], 1.0, 2)} viol."
    return txt


@dataclass(frozen=True)
class PairedTime:
    """Mean time to goal over the episodes that two cells both finish, matched by seed.

    Attributes
    ----------
    n : int
        Seeds that both cells finished (reached every goal).
    baseline, other : float
        Mean time to goal of the baseline cell and of the other cell over those seeds, seconds
        (NaN when ``n`` is 0).
    """

    n: int
    baseline: float
    other: float

    def as_dict(self) -> dict[str, Any]:
        """``{"n", "baseline", "other"}`` with ``None`` for NaN."""
        return {"n": self.n, "baseline": None if self.n == 0 else self.baseline,
                "other": None if self.n == 0 else self.other}


def paired_time_to_goal(baseline: Row, other: Row) -> PairedTime:
    """Time to goal of ``baseline`` and ``other`` over the seeds both finish.

    The mean over each cell's own successes compares different episodes when one controller
    also finishes harder ones; over the common successes it compares the same scenarios.

    Parameters
    ----------
    baseline, other : Row
        Two cells of one row (episodes carry ``seed``, ``success``, ``time_to_goal``).
    """
    def done(row: Row) -> dict[int, float]:
        return {int(e["seed"]): float(e["time_to_goal"]) for e in row.episodes
                if e.get("success") and e.get("time_to_goal") is not None}

    a, b = done(baseline), done(other)
    both = sorted(a.keys() & b.keys())
    if not both:
        return PairedTime(0, float("nan"), float("nan"))
    return PairedTime(len(both), float(np.mean([a[k] for k in both])), float(np.mean([b[k] for k in both])))


def paired_difference(baseline: Row, other: Row, key: str = "collisions") -> Stat:
    """Per-episode ``other - baseline`` of figure ``key`` over the seeds both cells ran: mean, std, 95 % t interval.

    The episodes of one seed are the same scenario (and, disturbed, the same noise draws), so the
    difference of each pair removes the scenario-to-scenario spread that dominates the unpaired
    interval of each cell (rings and clutter: per-episode standard deviations of 30-60 contacts).

    Parameters
    ----------
    baseline, other : Row
        Two cells of one row (episodes carry ``seed`` and ``key``).
    key : str
        An episode figure (``collisions``, ``safety_violations``, ``reward``...).
    """
    def by_seed(row: Row) -> dict[int, float]:
        return {int(e["seed"]): float(e[key]) for e in row.episodes if e.get(key) is not None}

    a, b = by_seed(baseline), by_seed(other)
    return _stat([b[k] - a[k] for k in sorted(a.keys() & b.keys())])


#: The criteria of `FamilyTable.regret_checks`, in order.
REGRET_CHECKS = ("success", "faster", "contacts (mean)", "contacts (paired)", "no contact, no violation")


@dataclass(frozen=True)
class RegretCheck:
    """One criterion of `FamilyTable.regret_checks` for one column.

    Attributes
    ----------
    ok, rows : int
        Rows that meet it, rows compared.
    failing : tuple of str
        ``family (size) condition`` of the rows that do not.
    """

    ok: int
    rows: int
    failing: tuple[str, ...] = ()

    def text(self) -> str:
        """``ok / rows``, then the failing rows in parentheses."""
        return f"{self.ok} / {self.rows}" + (f" ({', '.join(self.failing)})" if self.failing else "")

    def as_dict(self) -> dict[str, Any]:
        """``{"ok", "rows", "failing"}``."""
        return {"ok": self.ok, "rows": self.rows, "failing": list(self.failing)}


@dataclass
class FamilyTable:
    """The whole table: columns (controllers), rows (family, condition) and the run's settings.

    Attributes
    ----------
    columns : list of Column
    rows : list of FamilyRow
    with_violations : bool
        Cells also show the safety-margin violations (a safety filter is on).
    meta : dict
        Settings recorded in the JSON document (episodes, seed, horizon, pipeline...).
    baseline : str or None
        Key of the column the others are compared with (the guidance law alone): its paired time
        to goal with each other column (`paired_time_to_goal`) and the paired difference of the
        collisions (`paired_difference`) are added to the JSON cells and as the Markdown's second
        and third tables. None: no comparison.
    """

    columns: list[Column]
    rows: list[FamilyRow]
    with_violations: bool = False
    meta: dict[str, Any] = field(default_factory=dict)
    baseline: str | None = None

    def _compared(self) -> list[Column]:
        return [] if self.baseline is None else [c for c in self.columns if c.key != self.baseline]

    def _cells(self, row: FamilyRow, key: str) -> tuple[Row, Row] | None:
        """The baseline's cell and column ``key``'s in ``row``, or None (no baseline, the baseline itself, a failed cell)."""
        if self.baseline is None or key == self.baseline:
            return None
        base, cell = row.cells[self.baseline], row.cells[key]
        return None if base.skipped or cell.skipped else (base, cell)

    def paired(self, row: FamilyRow, key: str) -> PairedTime | None:
        """`paired_time_to_goal` of the baseline and column ``key`` in ``row`` (None without a baseline or data)."""
        pair = self._cells(row, key)
        return None if pair is None else paired_time_to_goal(*pair)

    def paired_collisions(self, row: FamilyRow, key: str) -> Stat | None:
        """`paired_difference` of the collisions, column ``key`` minus the baseline (None without a baseline or data).

        Parameters
        ----------
        row : FamilyRow
            One (family, condition) line.
        key : str
            A column key other than the baseline's.
        """
        pair = self._cells(row, key)
        return None if pair is None else paired_difference(*pair, "collisions")

    def paired_markdown(self) -> str:
        """Time to goal over the seeds both the baseline and each column finish, then the paired collisions ("" without a baseline)."""
        cols = self._compared()
        if not cols:
            return ""
        title = next(c.title for c in self.columns if c.key == self.baseline)
        head = ["family", "condition"] + [c.title for c in cols]

        def ttg(r: FamilyRow, key: str) -> str:
            p = self.paired(r, key)
            return "-" if p is None or p.n == 0 else f"{p.baseline:.1f} / {p.other:.1f} ({p.n})"

        def contacts(r: FamilyRow, key: str) -> str:
            d = self.paired_collisions(r, key)
            if d is None or d.n == 0:
                return "-"
            if d.std == 0:
                return f"{d.mean:+.2f} on every seed ({d.n})"
            return f"{d.mean:+.2f} [{d.lo:+.2f}, {d.hi:+.2f}] ({d.n})"

        lines: list[str] = []
        for caption, text in (
            (f"Time to goal over the episodes that {title} and the column both finish (same seeds): "
             "baseline s / column s (episodes).", ttg),
            (f"Collisions per episode, the column minus {title} over the same seeds: mean [95 % CI] "
             "(episodes); an interval above 0 means more contacts than the baseline.", contacts),
        ):
            lines += ([""] if lines else []) + [caption, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            lines += ["| " + " | ".join([r.label, r.condition, *(text(r, c.key) for c in cols)]) + " |" for r in self.rows]
        return "\n".join(lines)

    def regret_checks(self, success_tolerance: float = 0.02) -> dict[str, dict[str, RegretCheck]]:
        """How often each compared column is no worse than the baseline, per criterion ({} without a baseline).

        The criteria, each over the rows where both cells ran:

        - ``success``: the column's success rate is at least the baseline's minus
          ``success_tolerance`` (a fraction), and 1 where the baseline's is 1;
        - ``faster``: over the seeds both finish, the column's mean time to goal is lower (rows
          without a common success are not counted);
        - ``contacts (mean)``: the column's collisions per episode are at most the baseline's;
        - ``contacts (paired)``: the per-seed difference of the collisions is not measured above
          0 (its 95 % interval reaches 0 or below, `paired_collisions`);
        - with a filter, ``no contact, no violation``: every episode of the column has 0 of both.

        Parameters
        ----------
        success_tolerance : float
            Success points (as a fraction, 0.02 = 2 points) the column may lose to the baseline.
        """
        out: dict[str, dict[str, RegretCheck]] = {}
        for c in self._compared():
            tests: dict[str, list[tuple[str, bool]]] = {k: [] for k in REGRET_CHECKS}
            for r in self.rows:
                pair = self._cells(r, c.key)
                if pair is None or not pair[0].episodes or not pair[1].episodes:
                    continue
                label = f"{r.label} {r.condition}"
                base, cell = (x.stats() for x in pair)
                b, o = base["success"].mean, cell["success"].mean
                tests["success"].append((label, o >= b - success_tolerance - 1e-12 and (b < 1.0 or o == 1.0)))
                t = paired_time_to_goal(*pair)
                if t.n:
                    tests["faster"].append((label, t.other < t.baseline))
                tests["contacts (mean)"].append((label, cell["collisions"].mean <= base["collisions"].mean))
                tests["contacts (paired)"].append((label, not (paired_difference(*pair).lo > 0)))
                if self.with_violations:
                    clean = all(e.get("collisions", 0) == 0 and e.get("safety_violations", 0) == 0
                                for e in pair[1].episodes)
                    tests["no contact, no violation"].append((label, clean))
            out[c.key] = {k: RegretCheck(sum(ok for _, ok in v), len(v), tuple(lab for lab, ok in v if not ok))
                          for k, v in tests.items() if v or k != "no contact, no violation"}
        return out

    def regret_markdown(self, success_tolerance: float = 0.02) -> str:
        """`regret_checks` as a Markdown table: rows meeting each criterion / rows, and which fail ("" without a baseline).

        Parameters
        ----------
        success_tolerance : float
            As in `regret_checks` (a fraction).
        """
        checks = self.regret_checks(success_tolerance)
        if not checks:
            return ""
        cols = self._compared()
        title = next(c.title for c in self.columns if c.key == self.baseline)
        lines = [f"No worse than {title}: rows that meet each criterion / rows compared (the rows that do not). "
                 f"success: at least the baseline's minus {100 * success_tolerance:g} points, and 100 % where "
                 "it is; faster: over the seeds both finish; contacts (paired): the per-seed difference not "
                 "measured above 0.", "",
                 "| criterion | " + " | ".join(c.title for c in cols) + " |", "|---|" + "---|" * len(cols)]
        for k in REGRET_CHECKS:
            if not any(k in checks[c.key] for c in cols):
                continue
            lines.append(f"| {k} | " + " | ".join(checks[c.key][k].text() for c in cols) + " |")
        return "\n".join(lines)

    def figures(self) -> tuple[str, ...]:
        """The figures of every cell: `CELL_FIGURES`, without the violations when no filter is on."""
        return CELL_FIGURES if self.with_violations else CELL_FIGURES[:-1]

    def markdown(self) -> str:
        """The table in Markdown, preceded by a line saying what a cell holds."""
        what = "success % [95 % CI] / time to goal s (successful episodes) / collisions per episode"
        if self.with_violations:
            what += " / safety-margin violations per episode"
        head = ["family", "condition", "n"] + [c.title for c in self.columns]
        lines = [f"Cells: {what}.", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in self.rows:
            counts = sorted({len(r.cells[c.key].episodes) for c in self.columns if not r.cells[c.key].skipped})
            n = "/".join(map(str, counts)) or "0"
            cells = [cell_text(r.cells[c.key], self.with_violations).replace("|", "/") for c in self.columns]
            lines.append("| " + " | ".join([r.label, r.condition, n, *cells]) + " |")
        return "\n".join(lines)

    def csv(self) -> str:
        """CSV, one line per row: ``family, size, condition``, then per column ``<key>.episodes``,
        ``<key>.error`` and ``<key>.<figure>_mean, _ci_lo, _ci_hi, _n`` (success as a fraction)."""
        buf = io.StringIO()
        head = ["family", "size", "condition"]
        for c in self.columns:
            head += [f"{c.key}.episodes", f"{c.key}.error"]
            for f in self.figures():
                head += [f"{c.key}.{f}_{x}" for x in ("mean", "ci_lo", "ci_hi", "n")]
        w = csv.writer(buf)
        w.writerow(head)
        for r in self.rows:
            line: list[Any] = [r.family, r.size, r.condition]
            for c in self.columns:
                cell = r.cells[c.key]
                line += [len(cell.episodes), cell.skipped or ""]
                st = cell.stats()
                for f in self.figures():
                    s = st[f]
                    line += ["" if not np.isfinite(v) else repr(float(v)) for v in (s.mean, s.lo, s.hi)] + [s.n]
            w.writerow(line)
        return buf.getvalue()

    def as_json(self) -> dict[str, Any]:
        """The table as a JSON document: columns, rows with every figure's stats per cell, meta."""
        rows = []
        for r in self.rows:
            cells = {}
            for c in self.columns:
                cell = r.cells[c.key]
                cells[c.key] = {"folder": r.folders.get(c.key), "episodes": len(cell.episodes),
                                "error": cell.skipped, "wall_time_s": cell.wall_time,
                                "stats": {k: s.as_dict() for k, s in cell.stats().items()},
                                "text": cell_text(cell, self.with_violations)}
                paired = self.paired(r, c.key)
                if paired is not None:
                    cells[c.key]["paired_time_to_goal"] = paired.as_dict()
                    cells[c.key]["paired_collisions"] = self.paired_collisions(r, c.key).as_dict()
            rows.append({"family": r.family, "size": r.size, "condition": r.condition, "cells": cells})
        checks = {k: {name: c.as_dict() for name, c in v.items()} for k, v in self.regret_checks().items()}
        return {"columns": [{"key": c.key, "title": c.title, "spec": c.spec} for c in self.columns],
                "rows": rows, "baseline": self.baseline, "regret_checks": checks, **self.meta}

    def write(self, out: str | Path, stem: str = "families") -> list[Path]:
        """Write ``<stem>.csv``, ``<stem>.json`` and ``<stem>.md`` into ``out``; returns their paths.

        Parameters
        ----------
        out : path
            Folder (created if missing).
        stem : str
            File name without the suffix.
        """
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = [out / f"{stem}.csv", out / f"{stem}.json", out / f"{stem}.md"]
        atomic_write_text(paths[0], self.csv())
        atomic_write_text(paths[1], json.dumps(self.as_json(), indent=2) + "\n")
        extra = "".join(f"\n{part}\n" for part in (self.paired_markdown(), self.regret_markdown()) if part)
        atomic_write_text(paths[2], self.markdown() + "\n" + extra)
        return paths

