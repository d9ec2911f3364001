"""``formctl reproduce --out DIR [--quick]``: every table and figure of the study into one Markdown report."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from formctl.commands.backend import add_backend_args, executor_kwargs
from formctl.commands.common import positive_int, seed_int
from formctl.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``reproduce``."""
    p = sub.add_parser("reproduce", help="regenerate the paper-shaped tables (III-VI) and figures into a report")
    p.add_argument("--out", required=True, help="output folder (report.md, tables, figures, episodes)")
    p.add_argument("--quick", action="store_true", help="small sizes (a few minutes; what CI runs)")
    p.add_argument("--episodes", type=positive_int, default=None, help="episodes per configuration and condition")
    p.add_argument("--seeds", type=seed_int, nargs="+", default=None, help="seed blocks of the episodes")
    p.add_argument("--batch", type=positive_int, default=50, help="environments simulated at once")
    p.add_argument("--logs", nargs="+", default=None, metavar="LABEL=DIR",
                   help="training runs for Fig. 1 (default: folders with log.jsonl in formctl/policies/ and runs/)")
    p.add_argument("--overwrite", action="store_true", help="re-run results already in --out")
    add_backend_args(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the reproduction; print where the report is."""
    from formctl.analysis.report import FULL, QUICK, reproduce, single_threaded

    settings = QUICK if args.quick else FULL
    if args.episodes is not None:
        if args.episodes < 2:
            raise ConfigError(f"--episodes: need at least 2, got {args.episodes}")
        settings = replace(settings, episodes=args.episodes)
    if args.seeds:
        settings = replace(settings, seeds=tuple(args.seeds))
    logs = None
    if args.logs:
        logs = {}
        for item in args.logs:
            label, sep, folder = item.partition("=")
            if not sep or not label:
                raise ConfigError(f"--logs: expected LABEL=DIR, got {item!r}")
            if not (Path(folder) / "log.jsonl").exists():
                raise ConfigError(f"--logs: {folder} has no log.jsonl")
            logs[label] = Path(folder)
    with single_threaded():  # small-batch policy inference is fastest on one thread
        path = reproduce(Path(args.out), settings, quick=args.quick, logs=logs, batch=args.batch,
                         overwrite=args.overwrite, log=lambda m: print(m, file=sys.stderr), **executor_kwargs(args))
    print(f"report: {path}")
    return 0
