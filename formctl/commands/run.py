"""``formctl run --scenario SCENARIO``: multi-episode runs writing `.npz` episodes and ``metrics.json``."""

from __future__ import annotations

import argparse
from pathlib import Path

from formctl.builder import build_pipeline
from formctl.commands.common import add_episode_args, add_pipeline_args, add_scenario_arg, format_table, spec_from_args
from formctl.evaluation import evaluate, scenario_configs


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``run``."""
    p = sub.add_parser("run", help="run episodes of a scenario and save them")
    add_scenario_arg(p)
    p.set_defaults(scenario_default=None)
    add_episode_args(p)
    add_pipeline_args(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``args.episodes`` episodes; print the summary table."""
    spec = spec_from_args(args)
    configs = scenario_configs(args.scenario, args.episodes, args.seed)
    pipeline = build_pipeline(spec)
    seeds = [args.seed + i for i in range(args.episodes)]
    names = sorted({c.scenario.name for c in configs})
    name = names[0] if len(names) == 1 else args.scenario
    meta = {"scenario_name": name, "config": {"scenario": args.scenario, "pipeline": spec.as_dict(), "seed": args.seed}}
    doc = evaluate(configs, pipeline, seeds, Path(args.out), batch=args.batch, meta=meta, overwrite=args.overwrite,
                   progress=not args.no_progress, command="run")
    label = f"{name} {'disturbed' if args.noise else 'nominal'}"
    print(format_table({label: doc["summary"]}))
    print(f"wrote {len(doc['episodes'])} episodes and metrics.json to {args.out}")
    return 0
