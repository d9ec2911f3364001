"""``formctl ablate``: Table VI configurations plus the safety filter, nominal and disturbed, as one table.

Writes ``ablation.csv``, ``ablation.json`` and ``ablation.md`` (mean ± std [95 % CI] per
figure, verdicts on the paper's claims) and a bar chart ``ablation.png`` into ``--out``;
the episodes of every configuration are kept below it, and an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from formctl.analysis.ablation import CONDITIONS, ablation_configs, ablation_verdicts, run_rows
from formctl.analysis.tables import table_markdown, verdicts_markdown, write_table
from formctl.commands.backend import add_backend_args, executor_kwargs
from formctl.commands.common import add_episode_args, add_pipeline_args, add_scenario_arg, seed_int, spec_from_args
from formctl.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ablate``."""
    p = sub.add_parser("ablate", help="run the ablation study and write one table (CSV, JSON, Markdown)")
    add_scenario_arg(p, default="random")
    p.set_defaults(scenario_default="random")
    add_episode_args(p)
    add_pipeline_args(p)
    p.set_defaults(controller="residual-td3", episodes=50)
    p.add_argument("--seeds", type=seed_int, nargs="+", default=None,
                   help="seed blocks: each runs --episodes episodes from that seed (default: --seed)")
    p.add_argument("--versus", default="residual-ddpg",
                   help="second controller run in the full configuration (TD3 vs DDPG); 'none' to skip")
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS,
                   help="conditions to run (disturbed: the paper's Gaussian noise)")
    p.add_argument("--horizon", type=int, default=None, help="steps per episode (default: the scenario's)")
    add_backend_args(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the study; print the Markdown table and the verdicts."""
    if args.episodes < 2:
        raise ConfigError(f"--episodes: need at least 2 for a std and a confidence interval, got {args.episodes}")
    spec = spec_from_args(args)
    versus = None if args.versus in (None, "none") else args.versus
    configs = ablation_configs(spec, versus=versus)
    seeds = args.seeds or [args.seed]
    out = Path(args.out)
    t0 = time.perf_counter()
    from formctl.analysis.report import single_threaded

    with single_threaded():  # small-batch policy inference is fastest on one thread
        rows = run_rows(configs, args.scenario, args.episodes, seeds, out, conditions=args.conditions,
                        batch=args.batch, overwrite=args.overwrite, horizon=args.horizon,
                        log=lambda m: print(m, file=sys.stderr), progress=True, **executor_kwargs(args))
    verdicts = ablation_verdicts(rows)
    meta = {"scenario": args.scenario, "episodes_per_seed": args.episodes, "seeds": seeds,
            "base": spec.as_dict(), "wall_time_s": time.perf_counter() - t0}
    write_table(out, "ablation", rows, verdicts, meta)
    from formctl.analysis.plots import plot_ablation_bars

    plot_ablation_bars(rows, out / "ablation.png")
    print(table_markdown(rows))
    print()
    print(verdicts_markdown(verdicts))
    print(f"\nwrote {out / 'ablation.md'}, .csv, .json and ablation.png ({time.perf_counter() - t0:.0f} s)")
    return 0
