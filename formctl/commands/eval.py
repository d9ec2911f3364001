"""``formctl eval CHECKPOINT|CONTROLLER|GUIDANCE``: the paper's Table III/IV/V columns over many episodes.

With ``--families NAMES|all`` it evaluates TARGET (and the guidance law alone) on every scenario
family instead, one table row per family: `formctl.commands.eval_families`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from formctl.builder import PipelineSpec, build_pipeline
from formctl.commands.backend import add_backend_args, executor_kwargs
from formctl.commands.common import SCENARIO_HELP, add_episode_args, add_pipeline_args, positive_int
from formctl.commands.eval_families import add_family_args
from formctl.dynamics import GaussianDisturbance
from formctl.errors import ConfigError
from formctl.evaluation import evaluate, scenario_configs
from formctl.io import atomic_write_text, strict_json
from formctl.registry import GUIDANCE
from formctl.sweep.executor import Cell, raise_failures, run_cells

COLUMNS = (
    ("success", "success %"),
    ("reward", "avg. reward"),
    ("steps_success", "steps (succ.)"),
    ("time_to_goal", "time to goal s"),
    ("formation_error", "form. err m"),
    ("collisions", "collisions/ep"),
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``eval``."""
    p = sub.add_parser(
        "eval", help="evaluate a checkpoint, a controller or a guidance law (Tables III-V), or per family",
        description="Evaluate TARGET over --episodes episodes (Tables III-V). With --families, evaluate it on "
                    "every named scenario family instead (with the guidance law alone as the baseline), under "
                    "each of --conditions, one resumable cell per (family, condition, controller), and write "
                    "OUT/families.csv, families.json and families.md: success % [95 % CI] / time to goal / "
                    "collisions per episode (and margin violations with a filter) per family and controller. "
                    "Example: formctl eval residual-td3,residual-ddpg --families all --conditions nominal,disturbed")
    p.add_argument("target", help="checkpoint/policy file, registered controller (residual-td3, ...) or guidance "
                                  "law; with --families, a comma list of them")
    p.add_argument("--scenario", default="random", help=SCENARIO_HELP)
    add_episode_args(p, default_out="results/eval")
    add_pipeline_args(p)
    p.set_defaults(episodes=100, seed=10000)
    p.add_argument("--mismatch", default=None, help="model mismatch, e.g. gain_v=0.8,bias_omega=0.1,slip=0.2")
    p.add_argument("--horizon", type=positive_int, default=None, help="steps per episode (unset: the scenario's)")
    add_family_args(p)
    add_backend_args(p)
    p.set_defaults(func=main)


def table_summary(episodes: list[dict[str, Any]]) -> dict[str, tuple[float, float]]:
    """Mean and std of the table columns (success in %, steps and time to goal over successes)."""
    succ = np.array([e["success"] for e in episodes], float)
    cols: dict[str, np.ndarray] = {
        "success": 100 * succ,
        "reward": np.array([e["reward"] for e in episodes], float),
        "steps_success": np.array([e["steps"] for e in episodes if e["success"]], float),
        "time_to_goal": np.array([e["time_to_goal"] for e in episodes if e["success"]], float),
        "formation_error": np.array([e["formation_error"] for e in episodes], float),
        "collisions": np.array([e["collisions"] for e in episodes], float),
    }
    return {k: (float(v.mean()), float(v.std())) if v.size else (float("nan"), float("nan")) for k, v in cols.items()}


def format_rows(rows: dict[str, dict[str, tuple[float, float]]]) -> str:
    """Plain-text table, one row per setting, ``mean ± std`` cells."""
    header = ["setting"] + [t for _, t in COLUMNS]
    lines = [header]
    for name, s in rows.items():
        cells = [name]
        for key, _ in COLUMNS:
            m, sd = s[key]
            prec = 3 if key == "formation_error" else 1
            cells.append("-" if np.isnan(m) else f"{m:.{prec}f} ± {sd:.{prec}f}")
        lines.append(cells)
    widths = [max(len(r[c]) for r in lines) for c in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in lines)


def main(args: argparse.Namespace) -> int:
    """Evaluate ``args.target`` (one executor cell) and write episodes, ``metrics.json`` and ``table.json``."""
    if args.controller is not None:
        raise ConfigError("--controller: give the controller or checkpoint as the positional TARGET")
    if args.families is not None:
        from formctl.commands import eval_families

        return eval_families.main(args)
    if args.conditions is not None:
        raise ConfigError("--conditions: only with --families (use --noise for one disturbed run)")
    if "," in args.target and not Path(args.target).exists():
        raise ConfigError(f"TARGET: {args.target!r} names several targets; that needs --families")
    opts = {k: v for k, v in vars(args).items() if k != "func"}
    results = run_cells([Cell("eval", eval_cell, {"opts": opts})], progress=False, **executor_kwargs(args))
    raise_failures(results, "eval")
    label, summary, n = results["eval"].value
    print(format_rows({label: summary}))
    print(f"wrote {n} episodes, metrics.json and table.json to {args.out}")
    return 0


def eval_cell(opts: dict[str, Any]) -> tuple[str, dict[str, tuple[float, float]], int]:
    """The evaluation as an executor cell: writes ``--out``; returns ``(label, table summary, episodes)``."""
    from formctl.rl.mismatch import MismatchPlant, parse_mismatch  # numpy only, no torch

    args = argparse.Namespace(**opts)
    guidance, controller = args.guidance, args.target
    if args.target in GUIDANCE:
        guidance, controller = args.target, None
    spec = PipelineSpec(
        guidance=guidance, controller=controller, filter=args.filter, solver=args.solver, projection=args.projection,
        alpha=args.alpha, noise=args.noise, gate=args.gate,
    )
    pipeline = build_pipeline(spec)
    mm = parse_mismatch(args.mismatch)
    if not mm.nominal:
        pipeline.plant = MismatchPlant(mm, GaussianDisturbance() if args.noise else None)
    configs = scenario_configs(args.scenario, args.episodes, args.seed)
    seeds = [args.seed + i for i in range(args.episodes)]
    names = sorted({c.scenario.name for c in configs})
    horizon = getattr(args, "horizon", None)
    config = {"target": args.target, "scenario": args.scenario, "pipeline": spec.as_dict(), "mismatch": mm.as_dict(),
              "seed": args.seed}
    if horizon is not None:
        config["horizon"] = horizon
    meta = {"scenario_name": names[0] if len(names) == 1 else args.scenario, "config": config}
    out = Path(args.out)
    doc = evaluate(configs, pipeline, seeds, out, batch=args.batch, meta=meta, overwrite=args.overwrite,
                   progress=not args.no_progress and getattr(args, "backend", "local") == "local", command="eval",
                   outputs=("table.json",), horizon=horizon)
    label = f"{args.target} {'disturbed' if args.noise else 'nominal'}{'' if mm.nominal else ' mismatch'}"
    summary = table_summary(doc["episodes"])
    atomic_write_text(out / "table.json",
                      json.dumps(strict_json({"setting": label, **meta, "columns": summary}), indent=2, allow_nan=False))
    return label, summary, len(doc["episodes"])
