"""Analysis: plots, evaluation tables, bounded-perturbation checks, linear analysis."""
