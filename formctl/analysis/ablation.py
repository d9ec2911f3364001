"""The ablation study as data: Table VI configurations plus the safety filter, nominal and disturbed.

Each configuration is a `PipelineSpec` derived from one base spec. A configuration whose
stage is not available (not built yet, or an optional dependency missing) is kept as a
skipped row with the reason, so tables gain rows as stages land. Episodes are run through
`formctl.evaluation.evaluate` into ``out/<configuration>/<condition>/seed_<s>/``, one executor
cell each (`formctl.sweep.executor`: a local process pool or Ray), and a finished folder with
the same settings is reused, so an interrupted study resumes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from formctl.analysis.tables import Row, Verdict, compare, judge
from formctl.builder import PipelineSpec, build_pipeline
from formctl.errors import CheckpointError, ConfigError
from formctl.sweep.cells import cell_config, evaluate_cell, finished_episodes
from formctl.sweep.executor import Cell, CellResult, raise_failures, run_cells

__all__ = ["ablation_configs", "run_rows", "ablation_verdicts", "CONDITIONS"]

CONDITIONS = ("nominal", "disturbed")


def ablation_configs(base: PipelineSpec, *, versus: str | None = None) -> list[tuple[str, PipelineSpec]]:
    """The configurations of the study, derived from ``base`` (which must name a controller).

    ``full`` is ``base``; ``no-projection``, ``no-gate`` (lambda = 1), ``guidance-only`` switch one
    stage off (Table VI); ``filter-central`` / ``filter-decentral`` put the CBF-QP filter on and
    ``filter-none`` off; ``full-<versus>`` is ``base`` with the other controller (TD3 vs DDPG).
    A filter row pairs the filter with the safe projection (``safe-state``) when ``base`` uses the
    paper's state projection, since that projection moves robots after the filter certified them
    and would void the certificate; ``filter-none`` keeps ``base``'s projection.
    """
    if base.controller is None:
        raise ConfigError("--controller: the ablation needs a residual corrector (e.g. residual-td3 or random)")
    out = [
        ("full", base),
        ("no-projection", replace(base, projection="off")),
        ("no-gate", replace(base, gate="none")),
        ("guidance-only", replace(base, controller=None)),
    ]
    for mode in ("none", "central", "decentral"):
        if mode != base.filter:
            projection = "safe-state" if mode != "none" and base.projection == "state" else base.projection
            out.append((f"filter-{mode}", replace(base, filter=mode, projection=projection)))
    if versus is not None and versus != base.controller:
        out.append((f"full-{versus}", replace(base, controller=versus)))
    return out


def run_rows(
    configs: Sequence[tuple[str, PipelineSpec]],
    scenario: str,
    episodes: int,
    seeds: Sequence[int],
    out: Path,
    *,
    conditions: Sequence[str] = CONDITIONS,
    batch: int = 50,
    overwrite: bool = False,
    horizon: int | None = None,
    log: Callable[[str], None] = print,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = False,
) -> list[Row]:
    """Run every configuration under every condition; ``episodes`` per seed block.

    Each (configuration, condition, seed block) is one executor cell (`formctl.sweep.cells.evaluate_cell`)
    in ``out/<configuration>/<condition>/seed_<s>/``; finished cells are reused without being run.

    Parameters
    ----------
    configs : sequence of (name, PipelineSpec)
    scenario : str
        ``random`` (a random scenario per episode) or a TOML path / preset.
    episodes : int
        Episodes per seed block; seed block ``s`` runs episode seeds ``s, s+1, ...``.
    seeds : sequence of int
    out : Path
    conditions : sequence of str
        ``nominal`` and/or ``disturbed`` (the paper's Gaussian disturbance).
    batch, overwrite, horizon
        As in `evaluate`.
    log : callable
    backend, workers, address
        Where the cells run (`formctl.sweep.executor.run_cells`).
    progress : bool
        Progress bar over cells.

    Returns
    -------
    list of Row

    Raises
    ------
    FormctlError
        When a cell failed (`formctl.sweep.executor.raise_failures`) (after every other cell ran; a rerun retries only the failed ones).
    """
    rows: list[Row] = []
    cells: list[Cell] = []
    row_cells: list[list[str]] = []
    for cond in conditions:
        if cond not in CONDITIONS:
            raise ConfigError(f"condition: choose from {', '.join(CONDITIONS)}, got {cond!r}")
        for name, spec0 in configs:
            spec = replace(spec0, noise=cond == "disturbed")
            row = Row(name=name, condition=cond, spec=spec.as_dict())
            try:
                build_pipeline(spec)
            except (ConfigError, CheckpointError, FileNotFoundError) as exc:  # a stage not built or shipped yet
                row.skipped = str(exc)
                log(f"skip {row.label}: {exc}")
                rows.append(row)
                row_cells.append([])
                continue
            keys = []
            for s in seeds:
                key = f"{name}/{cond}/seed_{s}"
                kwargs = {"folder": str(out / key), "spec": spec.as_dict(), "scenario": scenario, "episodes": episodes,
                          "seed": int(s), "horizon": horizon, "batch": batch, "overwrite": overwrite}
                eps = None if overwrite else finished_episodes(
                    out / key, cell_config(spec.as_dict(), scenario, episodes, int(s), horizon))
                cells.append(Cell(key, evaluate_cell, kwargs))
                keys.append(key)
                if eps is not None:
                    cells[-1] = Cell(key, _cached, {"episodes": eps})
            rows.append(row)
            row_cells.append(keys)
    todo = [c for c in cells if c.func is not _cached]
    results = {c.key: CellResult(c.key, c.kwargs["episodes"]) for c in cells if c.func is _cached}
    results.update(run_cells(todo, backend=backend, workers=workers, address=address, progress=progress, log=log,
                             desc="ablation"))
    for row, keys in zip(rows, row_cells):
        if row.skipped:
            continue
        for key in keys:
            eps = results[key].value or []
            row.episodes.extend({**e, "file": f"{key}/{e['file']}"} for e in eps)
        row.wall_time = sum(results[k].wall_s for k in keys)
        if all(results[k].ok for k in keys):
            log(f"{row.label}: {len(row.episodes)} episodes in {row.wall_time:.1f} s")
    raise_failures(results, "ablation")
    return rows


def _cached(episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """A finished cell's episodes (never dispatched: marks a reused cell)."""
    return episodes


def _find(rows: Sequence[Row], name: str, cond: str = "nominal") -> Row | None:
    for r in rows:
        if r.name == name and r.condition == cond and not r.skipped and r.episodes:
            return r
    return None


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def ablation_verdicts(rows: Sequence[Row], condition: str = "nominal", alpha: float = 0.05) -> list[Verdict]:
    """Verdicts on the paper's claims from ``condition`` rows (two-sided tests at level ``alpha``)."""
    full = _find(rows, "full", condition)
    out: list[Verdict] = []

    def skipped(claim: str, *need: str) -> Verdict:
        return Verdict(claim, "skipped", f"needs rows: {', '.join(need)}")

    claim = "Kabsch projection is critical for the geometry (removing it multiplies formation error)"
    nop = _find(rows, "no-projection", condition)
    if full and nop:
        fa, fb, p = compare(nop, full, "formation_error")
        ok = fa >= 2 * fb and p < alpha
        out.append(Verdict(claim, judge(ok, nop, full, "formation_error", p, alpha),
                           f"form. err {fa:.4f} (no projection) vs {fb:.4f} m (full), x{fa / max(fb, 1e-12):.1f}, "
                           f"Welch p={p:.2g}", p))
    else:
        out.append(skipped(claim, "full", "no-projection"))

    claim = "Kabsch projection is critical for safety (removing it raises collisions)"
    if full and nop:
        ca_, cb, pc = compare(nop, full, "collisions")
        ok = ca_ > cb and pc < alpha
        out.append(Verdict(claim, judge(ok, nop, full, "collisions", pc, alpha),
                           f"collisions/ep {ca_:.2f} (no projection) vs {cb:.2f} (full), Welch p={pc:.2g}", pc))
    else:
        out.append(skipped(claim, "full", "no-projection"))

    claim = "Adaptive gate is essential (lambda = 1 lowers success)"
    nog = _find(rows, "no-gate", condition)
    if full and nog:
        sa, sb, p = compare(nog, full, "success")
        ok = sa < sb and p < alpha
        out.append(Verdict(claim, judge(ok, nog, full, "success", p, alpha),
                           f"success {_pct(sa)} (lambda = 1) vs {_pct(sb)} (gated), Fisher p={p:.2g}", p))
    else:
        out.append(skipped(claim, "full", "no-gate"))

    claim = "Guidance alone is insufficient (the residual raises success)"
    go = _find(rows, "guidance-only", condition)
    if full and go:
        sa, sb, p = compare(go, full, "success")
        ok = sa < sb and p < alpha
        out.append(Verdict(claim, judge(ok, go, full, "success", p, alpha),
                           f"success {_pct(sa)} (guidance only) vs {_pct(sb)} (full), Fisher p={p:.2g}", p))
    else:
        out.append(skipped(claim, "full", "guidance-only"))

    claim = "(formctl) The residual shortens the time to goal"
    if full and go:
        ta, tb, p = compare(full, go, "time_to_goal")
        ok = ta < tb and p < alpha
        out.append(Verdict(claim, judge(ok, full, go, "time_to_goal", p, alpha),
                           f"time to goal {ta:.1f} s (full) vs {tb:.1f} s (guidance only), over successes, Welch p={p:.2g}",
                           p))
    else:
        out.append(skipped(claim, "full", "guidance-only"))

    claim = "TD3 outperforms DDPG (higher success rate)"
    td3 = ddpg = None
    for r in rows:
        if r.condition != condition or r.skipped or not r.episodes:
            continue
        if r.spec.get("controller") == "residual-td3" and r.name in ("full", "full-residual-td3"):
            td3 = r
        if r.spec.get("controller") == "residual-ddpg" and r.name in ("full", "full-residual-ddpg"):
            ddpg = r
    if td3 and ddpg:
        sa, sb, p = compare(td3, ddpg, "success")
        ra, rb, pr = compare(td3, ddpg, "reward")
        ok = sa > sb and p < alpha
        out.append(Verdict(claim, judge(ok, td3, ddpg, "success", p, alpha),
                           f"success {_pct(sa)} (TD3) vs {_pct(sb)} (DDPG), Fisher p={p:.2g}; "
                           f"reward {ra:.0f} vs {rb:.0f} (p={pr:.2g})", p))
    else:
        out.append(skipped(claim, "full with residual-td3", "full with residual-ddpg"))

    claim = "(formctl) The CBF-QP safety filter lowers safety violations"
    on = _find(rows, "filter-central", condition) or (full if full and full.spec.get("filter") == "central" else None)
    off = _find(rows, "filter-none", condition) or (full if full and full.spec.get("filter") == "none" else None)
    if on and off and on is not off:
        va, vb, p = compare(on, off, "safety_violations")
        ok = va < vb and p < alpha
        out.append(Verdict(claim, judge(ok, on, off, "safety_violations", p, alpha),
                           f"violations/ep {va:.2f} (central filter) vs {vb:.2f} (none), p={p:.2g}", p))
    else:
        out.append(skipped(claim, "filter-central", "filter-none"))
    return out
