"""Evaluation tables as data: per-configuration statistics, CSV / JSON / Markdown, claim verdicts.

Statistics are over episodes: mean, sample std (ddof = 1) and a 95 % confidence interval
of the mean (Student t; Wilson score interval for the success rate, which stays inside
[0, 1] and is not degenerate at 0 % or 100 %). Verdicts compare two rows with a two-sided
test at the 5 % level (Fisher's exact test for success rates, Welch's t-test otherwise). A claim
the test does not back is ``underpowered`` rather than ``not supported`` while its rows have
fewer episodes than it takes to detect a medium effect (Cohen's d or h = 0.5) with 80 % power:
63 per row at the 5 % level (`judge`, `required_episodes`).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formctl.io import atomic_write_text

__all__ = [
    "FIGURES",
    "Stat",
    "episode_stats",
    "Row",
    "Verdict",
    "compare",
    "table_csv",
    "table_markdown",
    "table_json",
    "verdicts_markdown",
    "judge",
    "required_episodes",
    "EFFECT_OF_INTEREST",
    "POWER",
    "write_table",
]

#: (key in metrics.json episodes, column title, scale, decimals)
FIGURES: tuple[tuple[str, str, float, int], ...] = (
    ("success", "success %", 100.0, 1),
    ("reward", "reward", 1.0, 1),
    ("steps", "steps", 1.0, 1),
    ("steps_success", "steps (succ.)", 1.0, 1),
    ("time_to_goal", "time to goal s", 1.0, 1),
    ("formation_error", "form. err m", 1.0, 4),
    ("collisions", "collisions/ep", 1.0, 2),
    ("safety_violations", "violations/ep", 1.0, 2),
    ("filter_fallbacks", "fallbacks/ep", 1.0, 2),
)


@dataclass(frozen=True)
class Stat:
    """Mean, sample std, 95 % CI ``[lo, hi]`` and count of one figure (NaN when ``n == 0``)."""

    mean: float
    std: float
    lo: float
    hi: float
    n: int

    def as_dict(self) -> dict[str, float | int | None]:
        """JSON-safe dict (NaN -> None)."""
        f = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
        return {"mean": f(self.mean), "std": f(self.std), "ci95": [f(self.lo), f(self.hi)], "n": self.n}


def _stat(values: Sequence[float], proportion: bool = False) -> Stat:
    from scipy import stats  # here, not at module level: scipy.stats costs ~0.5 s of CLI start-up

    x = np.asarray([v for v in values if v is not None], float)
    n = len(x)
    if n == 0:
        return Stat(np.nan, np.nan, np.nan, np.nan, 0)
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if n > 1 else 0.0
    if proportion:
        z = stats.norm.ppf(0.975)
        centre = (mean + z * z / (2 * n)) / (1 + z * z / n)
        half = z * np.sqrt(mean * (1 - mean) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        return Stat(mean, std, float(centre - half), float(centre + half), n)
    half = float(stats.t.ppf(0.975, n - 1) * std / np.sqrt(n)) if n > 1 else np.nan
    return Stat(mean, std, mean - half, mean + half, n)


def episode_stats(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Stat]:
    """`Stat` of every figure in `FIGURES` over ``metrics.json`` episode entries.

    ``time_to_goal`` and ``steps_success`` are over successful episodes only.
    """
    out = {}
    for key, *_ in FIGURES:
        if key == "steps_success":
            vals = [float(e["steps"]) if e.get("success") else None for e in episodes]
        else:
            vals = [None if e.get(key) is None else float(e[key]) for e in episodes]
        out[key] = _stat(vals, proportion=key == "success")
    return out


@dataclass
class Row:
    """One configuration of a table.

    Attributes
    ----------
    name : str
        Configuration name (``full``, ``no-projection``, ...).
    condition : str
        ``nominal`` or ``disturbed``.
    spec : dict
        The `PipelineSpec` as a dict.
    episodes : list of dict
        ``metrics.json`` entries (empty when skipped).
    skipped : str or None
        Why the configuration was not run (a stage that is not built yet).
    wall_time : float
        Seconds spent running it.
    """

    name: str
    condition: str
    spec: dict[str, Any]
    episodes: list[dict[str, Any]] = field(default_factory=list)
    skipped: str | None = None
    wall_time: float = 0.0

    @property
    def label(self) -> str:
        """``name (condition)``."""
        return f"{self.name} ({self.condition})"

    def stats(self) -> dict[str, Stat]:
        """`episode_stats` of the row's episodes."""
        return episode_stats(self.episodes)

    def values(self, key: str) -> np.ndarray:
        """Per-episode values of ``key`` (None dropped), ``(n,)``."""
        if key == "steps_success":
            return np.asarray([float(e["steps"]) for e in self.episodes if e.get("success")], float)
        return np.asarray([float(e[key]) for e in self.episodes if e.get(key) is not None], float)


@dataclass(frozen=True)
class Verdict:
    """A claim checked on two rows.

    Attributes
    ----------
    claim : str
    verdict : str
        ``supported``, ``not supported``, ``underpowered`` (not significant, but too few episodes
        to detect the effect: `judge`) or ``skipped``.
    evidence : str
        The numbers behind it.
    p_value : float or None
    """

    claim: str
    verdict: str
    evidence: str
    p_value: float | None = None


#: The power rule of `judge`: the smallest effect worth detecting (Cohen's d for means, Cohen's h
#: for success rates; 0.5 is a "medium" effect) and the power wanted for it.
EFFECT_OF_INTEREST = 0.5
POWER = 0.8


def required_episodes(alpha: float = 0.05, power: float = POWER, effect: float = EFFECT_OF_INTEREST) -> int:
    """Episodes per row that detect ``effect`` (Cohen's d or h) with ``power`` in a two-sided test at ``alpha``.

    The normal approximation ``n = ceil(2 (z_{1 - alpha/2} + z_power)^2 / effect^2)``: 63 at the
    defaults (``alpha`` 0.05, ``power`` 0.8, ``effect`` 0.5).
    """
    from scipy.stats import norm

    return math.ceil(2 * (norm.ppf(1 - alpha / 2) + norm.ppf(power)) ** 2 / effect**2)


def judge(ok: bool, a: Row, b: Row, key: str, p: float, alpha: float = 0.05) -> str:
    """The verdict of a claim tested on ``key`` between rows ``a`` and ``b`` with p-value ``p``.

    ``supported`` when the numbers back it (``ok``: the claimed direction and ``p < alpha``);
    otherwise ``underpowered`` when ``p >= alpha`` and either row has fewer episodes with a value
    of ``key`` than `required_episodes` (``alpha``), else ``not supported``. A failed claim with
    a significant result the other way stays ``not supported`` at any size.
    """
    if ok:
        return "supported"
    n = min(len(a.values(key)), len(b.values(key)))
    if not (p < alpha) and n < required_episodes(alpha):
        return "underpowered"
    return "not supported"


def compare(a: Row, b: Row, key: str) -> tuple[float, float, float]:
    """``(mean_a, mean_b, p)``: two-sided test of ``key`` between rows (Fisher for success, Welch otherwise)."""
    from scipy import stats

    va, vb = a.values(key), b.values(key)
    if not len(va) or not len(vb):
        return float("nan"), float("nan"), float("nan")
    if key == "success":
        sa, sb = int(va.sum()), int(vb.sum())
        p = stats.fisher_exact([[sa, len(va) - sa], [sb, len(vb) - sb]]).pvalue
    elif np.all(va == va[0]) and np.all(vb == vb[0]):
        p = 1.0 if va[0] == vb[0] else 0.0
    else:
        import warnings

        with warnings.catch_warnings():  # near-constant samples: scipy warns, the p-value is still usable
            warnings.simplefilter("ignore", RuntimeWarning)
            p = stats.ttest_ind(va, vb, equal_var=False).pvalue
    return float(va.mean()), float(vb.mean()), float(p)


def _cell(s: Stat, scale: float, dec: int, ci: bool) -> str:
    if s.n == 0:
        return "-"
    txt = f"{s.mean * scale:.{dec}f} ± {s.std * scale:.{dec}f}"
    if ci and np.isfinite(s.lo):
        txt += f" [{s.lo * scale:.{dec}f}, {s.hi * scale:.{dec}f}]"
    return txt


def table_markdown(rows: Sequence[Row], *, ci: bool = True, keys: Sequence[str] | None = None) -> str:
    """A Markdown table of ``rows``: one line per row, ``mean ± std [95 % CI]`` per figure; skipped rows say why.

    ``ci`` adds the interval; ``keys`` selects figures of `FIGURES` (default all).
    """
    figs = [f for f in FIGURES if keys is None or f[0] in keys]
    head = ["configuration", "condition", "n"] + [t for _, t, _, _ in figs]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r.skipped:
            lines.append(f"| {r.name} | {r.condition} | 0 | skipped: {r.skipped} |" + " |" * (len(figs) - 1))
            continue
        st = r.stats()
        cells = [_cell(st[k], sc, d, ci) for k, _, sc, d in figs]
        lines.append("| " + " | ".join([r.name, r.condition, str(len(r.episodes))] + cells) + " |")
    return "\n".join(lines)


def table_csv(rows: Sequence[Row]) -> str:
    """CSV of ``rows``: one line per row; ``<key>_mean, _std, _ci_lo, _ci_hi, _n`` per figure; ``skipped`` column."""
    buf = io.StringIO()
    cols = ["configuration", "condition", "episodes", "skipped", "wall_time_s"]
    for key, *_ in FIGURES:
        cols += [f"{key}_mean", f"{key}_std", f"{key}_ci_lo", f"{key}_ci_hi", f"{key}_n"]
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        line: list[Any] = [r.name, r.condition, len(r.episodes), r.skipped or "", f"{r.wall_time:.2f}"]
        st = r.stats()
        for key, *_ in FIGURES:
            s = st[key]
            line += ["" if not np.isfinite(v) else repr(float(v)) for v in (s.mean, s.std, s.lo, s.hi)] + [s.n]
        w.writerow(line)
    return buf.getvalue()


def table_json(rows: Sequence[Row], verdicts: Sequence[Verdict] = (), meta: Mapping[str, Any] | None = None) -> dict:
    """The table as a JSON document (rows with stats, verdicts, meta)."""
    return {
        "rows": [
            {"configuration": r.name, "condition": r.condition, "spec": r.spec, "episodes": len(r.episodes),
             "skipped": r.skipped, "wall_time_s": r.wall_time,
             "stats": {k: s.as_dict() for k, s in r.stats().items()}}
            for r in rows
        ],
        "verdicts": [{"claim": v.claim, "verdict": v.verdict, "evidence": v.evidence, "p_value": v.p_value}
                     for v in verdicts],
        **dict(meta or {}),
    }


def verdicts_markdown(verdicts: Sequence[Verdict]) -> str:
    """A Markdown table of verdicts."""
    lines = ["| claim (paper) | verdict | evidence |", "|---|---|---|"]
    lines += [f"| {v.claim} | **{v.verdict}** | {v.evidence} |" for v in verdicts]
    return "\n".join(lines)


def write_table(out: Any, stem: str, rows: Sequence[Row], verdicts: Sequence[Verdict] = (),
                meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Write ``rows`` (and ``verdicts``, ``meta``) as ``<stem>.csv``, ``<stem>.json`` and ``<stem>.md`` into ``out``.

    Returns the JSON document.
    """
    from pathlib import Path

    out = Path(out)
    doc = table_json(rows, verdicts, meta)
    atomic_write_text(out / f"{stem}.csv", table_csv(rows))
    atomic_write_text(out / f"{stem}.json", json.dumps(doc, indent=2) + "\n")
    md = table_markdown(rows)
    if verdicts:
        md += "\n\n" + verdicts_markdown(verdicts)
    atomic_write_text(out / f"{stem}.md", md + "\n")
    return doc
