"""Analysis: plots, evaluation tables, bounded-perturbation checks, linear analysis.

Submodules are imported on use (casadi, python-control and matplotlib load only when needed):
`perturbation` (Eq. (9) checks, deviation sweeps), `linear` (casadi linearisation,
python-control models and gains), `tables` (statistics, CSV/JSON/Markdown, verdicts),
`ablation` (the Table VI study), `plots` (figures from saved results), `report` (``formctl
reproduce``).
"""

__all__ = ["perturbation", "linear", "tables", "ablation", "plots", "report"]
