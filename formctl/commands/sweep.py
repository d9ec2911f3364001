"""``formctl sweep SPEC.toml --out DIR``: a grid of pipeline settings x scenarios x seeds x conditions.

Each cell is its own resumable run folder (``metrics.json`` per cell); the combined table
(``sweep.csv``, ``sweep.json``, ``sweep.md`` with 95 % CIs) and ``sweep.png`` are written at the
end. See docs/sweeps.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from formctl.commands.backend import add_backend_args, executor_kwargs


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``sweep``."""
    p = sub.add_parser("sweep", help="run a grid of pipeline settings over scenarios, seeds and conditions")
    p.add_argument("spec", help="sweep spec (TOML: [sweep] scenarios/episodes/seeds/conditions, [grid] fields)")
    p.add_argument("--out", required=True, help="output folder (one run folder per cell, the combined table)")
    add_backend_args(p)
    p.add_argument("--overwrite", action="store_true", help="re-run cells that already finished")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the sweep; print the table; exit 1 when a cell failed (the others are kept)."""
    from formctl.analysis.tables import table_markdown
    from formctl.sweep.executor import run_cells  # noqa: F401 - fail fast on a bad backend below
    from formctl.sweep.runner import run_sweep
    from formctl.sweep.spec import load_sweep

    spec = load_sweep(args.spec)
    out = Path(args.out)
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    log(f"sweep: {spec.cell_count()} cells ({len(spec.points())} grid points x {len(spec.scenarios)} scenarios x "
        f"{len(spec.conditions)} conditions x {len(spec.seeds)} seed blocks) on {args.backend}")
    res = run_sweep(spec, out, overwrite=args.overwrite, progress=not args.no_progress, log=log,
                    **executor_kwargs(args))
    print(table_markdown(res["rows"]))
    print(f"\nwrote {out / 'sweep.md'}, .csv, .json, sweep.png and cells.json")
    if res["failed"]:
        from formctl.sweep.executor import failures_message

        print(f"formctl: error: {failures_message({k: res['results'][k] for k in res['results']})}; "
              "run the same command again to retry them", file=sys.stderr)
        return 1
    return 0
