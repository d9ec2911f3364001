"""``formctl compare``: guidance laws side by side on the same scenarios.

Every guidance law named by ``--guidance a,b,c`` runs through the same pipeline (filter,
projection, corrector) on the same episodes, under each condition of ``--conditions``
(``nominal``, ``disturbed``). Each setting is an ordinary `evaluate` run in
``OUT/<guidance>-<condition>/`` (episodes + ``metrics.json``, resumable); the comparison is
written to ``OUT/compare.csv``, ``OUT/compare.json`` and ``OUT/compare.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from formctl.builder import build_pipeline
from formctl.commands.backend import add_backend_args, executor_kwargs
from formctl.commands.common import (
    CONDITIONS,
    add_episode_args,
    add_pipeline_args,
    add_scenario_arg,
    parse_conditions,
    spec_from_args,
)
from formctl.errors import ConfigError
from formctl.evaluation import evaluate, scenario_configs
from formctl.generators import paper_scenario
from formctl.io import atomic_write_text
from formctl.pipeline import FilterResult, Guidance, SafetyFilter
from formctl.registry import GUIDANCE
from formctl.sweep.executor import Cell, raise_failures, run_cells
from formctl.world import World

__all__ = ["CONDITIONS", "DEFAULT_LAWS", "DEFAULT_EPISODES", "add_parser", "main", "TimedGuidance", "TimedFilter", "COLUMNS", "compare", "compare_cell"]

#: What ``formctl compare`` with no flags runs: every guidance law, a handful of episodes each.
DEFAULT_LAWS = ("paper", "virtual", "nmpc")
DEFAULT_EPISODES = 5

#: (key in a comparison row, column title)
COLUMNS = (
    ("success_rate", "success %"),
    ("time_to_goal", "time to goal s"),
    ("formation_error", "form. err m"),
    ("collisions", "collisions/ep"),
    ("safety_violations", "violations/ep"),
    ("control_effort", "effort m2/s2"),
    ("guidance_ms", "guidance ms/step"),
    ("filter_ms", "filter ms/step"),
)


@dataclass
class TimedGuidance:
    """Wraps a `Guidance` and records the wall time of every ``command`` call.

    Attributes
    ----------
    inner : Guidance
    times : list of float
        Seconds per call, divided by the batch size (per environment and step).
    """

    inner: Guidance
    times: list[float] = field(default_factory=list)

    @property
    def name(self) -> str:
        """The wrapped law's name."""
        return self.inner.name

    def reset(self, world: World, poses: np.ndarray) -> Any:
        """Delegates to the wrapped law."""
        return self.inner.reset(world, poses)

    def command(self, poses: np.ndarray, world: World, state: Any) -> tuple[np.ndarray, Any]:
        """Delegates and times; controls ``(B, N, 2)``."""
        t0 = time.perf_counter()
        out = self.inner.command(poses, world, state)
        self.times.append((time.perf_counter() - t0) / poses.shape[0])
        return out


@dataclass
class TimedFilter:
    """Wraps a `SafetyFilter`, recording the wall time per environment and step (s)."""

    inner: SafetyFilter
    times: list[float] = field(default_factory=list)

    @property
    def name(self) -> str:
        """The wrapped filter's name."""
        return self.inner.name

    def filter(self, poses: np.ndarray, controls: np.ndarray, world: World) -> FilterResult:
        """Delegates and times."""
        t0 = time.perf_counter()
        out = self.inner.filter(poses, controls, world)
        self.times.append((time.perf_counter() - t0) / poses.shape[0])
        return out


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``compare``."""
    p = sub.add_parser("compare", help="compare guidance laws on the same episodes")
    add_scenario_arg(p, default="random")
    p.set_defaults(scenario_default="random")
    p.add_argument("--conditions", default="nominal",
                   help="comma list of nominal, disturbed (disturbed = the paper's Gaussian noise)")
    p.add_argument("--add-paper", action="store_true", help="append the paper preset as one more episode")
    p.add_argument("--goal-radius", type=float, default=None, help="override r_g (m); default: the scenario's")
    add_episode_args(p, default_out="out/compare")
    add_pipeline_args(p)
    add_backend_args(p)
    # without flags: every guidance law over a handful of episodes (a first look, not a study)
    p.set_defaults(func=main, guidance=",".join(DEFAULT_LAWS), episodes=DEFAULT_EPISODES)
    for action in p._actions:
        if action.dest == "guidance":
            action.help = "comma list of guidance laws: paper, virtual, nmpc"


def _row(doc: dict[str, Any], timed_g: TimedGuidance, timed_f: TimedFilter | None) -> dict[str, Any]:
    s = doc["summary"]

    def mean(key: str) -> float | None:
        v = s.get(key)
        return None if not v or v.get("mean") is None else float(v["mean"])

    g = np.asarray(timed_g.times) * 1e3
    f = np.asarray(timed_f.times) * 1e3 if timed_f is not None else np.zeros(0)
    return {
        "episodes": len(doc["episodes"]),
        "success_rate": 100.0 * (mean("success") or 0.0),
        "time_to_goal": mean("time_to_goal"),
        "formation_error": mean("formation_error"),
        "collisions": mean("collisions"),
        "collisions_total": int(sum(e["collisions"] for e in doc["episodes"])),
        "safety_violations": mean("safety_violations"),
        "control_effort": mean("control_effort"),
        "guidance_ms": float(np.median(g)) if g.size else None,
        "guidance_ms_p99": float(np.percentile(g, 99)) if g.size else None,
        "filter_ms": float(np.median(f)) if f.size else None,
    }


def compare(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """Run every (guidance, condition) setting; returns rows keyed ``guidance/condition``."""
    laws = [g.strip() for g in args.guidance.split(",") if g.strip()]
    for g in laws:
        if g not in GUIDANCE:
            raise ConfigError(f"--guidance: unknown guidance {g!r}; choose from {', '.join(sorted(GUIDANCE))}")
    conds = parse_conditions(args.conditions)
    if not laws:
        raise ConfigError("--guidance and --conditions need at least one entry each")
    opts = {k: v for k, v in vars(args).items() if k != "func"}
    cells = [Cell(f"{law}-{cond}", compare_cell, {"opts": opts, "law": law, "cond": cond})
             for law in laws for cond in conds]
    results = run_cells(cells, progress=len(cells) > 1, desc="compare",
                        log=lambda m: print(m, file=sys.stderr), **executor_kwargs(args))
    raise_failures(results, "compare")
    return {f"{law}/{cond}": results[f"{law}-{cond}"].value for law in laws for cond in conds}


def compare_cell(opts: dict[str, Any], law: str, cond: str) -> dict[str, Any]:
    """One (guidance, condition) setting in ``OUT/<law>-<cond>/`` (an executor cell); returns its row."""
    args = argparse.Namespace(**opts)
    configs = scenario_configs(args.scenario, args.episodes, args.seed)
    seeds = [args.seed + i for i in range(args.episodes)]
    if args.add_paper:
        configs = configs + [paper_scenario()]
        seeds = seeds + [args.seed + args.episodes]
    base = spec_from_args(argparse.Namespace(**{**opts, "guidance": law, "noise": False}))
    spec = replace(base, guidance=law, noise=cond == "disturbed")
    pipe = build_pipeline(spec)
    tg = TimedGuidance(pipe.guidance)
    tf = TimedFilter(pipe.safety_filter) if pipe.safety_filter is not None else None
    pipe = replace(pipe, guidance=tg, safety_filter=tf)
    meta = {"config": {"scenario": args.scenario, "add_paper": args.add_paper, "pipeline": spec.as_dict(),
                       "seed": args.seed, "goal_radius": args.goal_radius}}
    doc = evaluate(configs, pipe, seeds, Path(args.out) / f"{law}-{cond}", batch=args.batch, meta=meta,
                   overwrite=args.overwrite, goal_radius=args.goal_radius, progress=False)
    return {"guidance": law, "condition": cond, **_row(doc, tg, tf)}


def _fmt(v: Any, key: str) -> str:
    if v is None:
        return "-"
    if key == "formation_error":
        return f"{v:.4f}"
    if key.endswith("_ms"):
        return f"{v:.3f}"
    return f"{v:.1f}" if isinstance(v, float) else str(v)


def table(rows: dict[str, dict[str, Any]]) -> str:
    """Plain-text table of the comparison rows."""
    header = ["setting"] + [t for _, t in COLUMNS]
    lines = [header] + [[k] + [_fmt(r[c], c) for c, _ in COLUMNS] for k, r in rows.items()]
    widths = [max(len(r[i]) for r in lines) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in lines)


def write_outputs(rows: dict[str, dict[str, Any]], out: Path) -> list[Path]:
    """Write ``compare.csv``, ``compare.json`` and ``compare.png`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    keys = ["setting", "guidance", "condition", "episodes"] + [c for c, _ in COLUMNS] + [
        "collisions_total", "guidance_ms_p99"]
    lines: list[Path] = []
    with (out / "compare.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for k, r in rows.items():
            w.writerow({"setting": k, **{c: r.get(c) for c in keys[1:]}})
    atomic_write_text(out / "compare.json", json.dumps(rows, indent=2))
    lines.append(out / "compare.csv")
    lines.append(out / "compare.json")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [c for c in COLUMNS if c[0] != "safety_violations"]
    laws = list(dict.fromkeys(r["guidance"] for r in rows.values()))
    conds = list(dict.fromkeys(r["condition"] for r in rows.values()))
    fig, axes = plt.subplots(1, len(cols), figsize=(3.0 * len(cols), 3.2))
    width = 0.8 / max(len(conds), 1)
    for ax, (key, title) in zip(axes, cols):
        for j, cond in enumerate(conds):
            vals = [rows.get(f"{law}/{cond}", {}).get(key) for law in laws]
            ax.bar(np.arange(len(laws)) + j * width, [0.0 if v is None else v for v in vals], width, label=cond)
        ax.set_xticks(np.arange(len(laws)) + width * (len(conds) - 1) / 2, laws)
        ax.set_title(title, fontsize=9)
        top = ax.get_ylim()[1]
        ax.set_ylim(0.0, top if top > 0 else 1.0)
    axes[0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "compare.png", dpi=110)
    plt.close(fig)
    lines.append(out / "compare.png")
    return lines


def main(args: argparse.Namespace) -> int:
    """Run the comparison, print the table, write CSV/JSON/PNG."""
    rows = compare(args)
    print(table(rows))
    files = write_outputs(rows, Path(args.out))
    print("wrote " + ", ".join(str(f) for f in files))
    return 0


