"""Sweeps over pipeline settings, and the executor every multi-run command shares (local pool or Ray)."""

from formctl.sweep.executor import BACKENDS, Cell, CellResult, run_cells
from formctl.sweep.runner import run_sweep
from formctl.sweep.spec import SweepSpec, load_sweep

__all__ = ["BACKENDS", "Cell", "CellResult", "run_cells", "run_sweep", "SweepSpec", "load_sweep"]
