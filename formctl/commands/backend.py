"""``--backend --workers --address``: the executor flags of every multi-run command (same names everywhere)."""

from __future__ import annotations

import argparse
from typing import Any

from formctl.sweep.executor import BACKENDS


def add_backend_args(p: argparse.ArgumentParser) -> None:
    """Register ``--backend --workers --address`` on ``p``."""
    p.add_argument("--backend", default="local", choices=BACKENDS,
                   help="where cells run: local (a process pool, default) or ray (needs formctl[ray])")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel cells: local pool size, or CPUs of a Ray started here (default: CPU count)")
    p.add_argument("--address", default=None,
                   help="Ray cluster to join, e.g. ray://head:10001 or auto (default: RAY_ADDRESS, else a local Ray)")


def executor_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """``backend``, ``workers``, ``address`` of the parsed flags (for `formctl.sweep.executor.run_cells`)."""
    return {"backend": getattr(args, "backend", "local"), "workers": getattr(args, "workers", None),
            "address": getattr(args, "address", None)}
