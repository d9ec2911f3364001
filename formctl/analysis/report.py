"""One-command reproduction: the paper-shaped tables (III-VI) and figures into a Markdown report.

`reproduce` runs, in order: the ablation study (which also supplies Tables III-V from the
full configuration with each shipped policy), the bounded-perturbation checks (Eq. (9) and
a deviation sweep), the linear analysis, and then draws every figure from the files those
steps saved. It never trains: the shipped TD3/DDPG policies are used where they exist;
where they do not, their rows are reported as skipped and the Table VI ablation runs with
the bounded random corrector as a stand-in (said so in the report).
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from formctl.analysis.ablation import ablation_configs, ablation_verdicts, run_rows
from formctl.analysis.tables import Row, table_markdown, verdicts_markdown, write_table
from formctl.builder import PipelineSpec, build_pipeline
from formctl.errors import CheckpointError, ConfigError
from formctl.io import atomic_write_text

__all__ = [
    "ReproduceSettings", "QUICK", "FULL", "reproduce", "available", "find_training_logs", "versions", "single_threaded",
]


@dataclass(frozen=True)
class ReproduceSettings:
    """Sizes of a reproduction run.

    Attributes
    ----------
    episodes : int
        Episodes per configuration, condition and seed block (random scenarios).
    seeds : tuple of int
        Seed blocks.
    sweep_episodes, sweep_draws : int
        Episodes and residual draws per bound in the deviation sweep.
    sweep_bounds : tuple of float
        Residual bounds of the sweep.
    linear_steps, linear_draws : int
        Horizon and Monte-Carlo draws of the linear-vs-nonlinear comparison.
    gif_stride : int
        Recorded steps per animation frame.
    """

    episodes: int = 50
    seeds: tuple[int, ...] = (10_000,)
    sweep_episodes: int = 20
    sweep_draws: int = 4
    sweep_bounds: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4, 0.7, 1.0)
    linear_steps: int = 40
    linear_draws: int = 200
    gif_stride: int = 3


QUICK = ReproduceSettings(episodes=8, sweep_episodes=6, sweep_draws=2, sweep_bounds=(0.05, 0.2, 1.0),
                          linear_steps=40, linear_draws=64, gif_stride=6)
FULL = ReproduceSettings()


@contextmanager
def single_threaded() -> Iterator[None]:
    """Run policy inference single-threaded (small batches; a shared machine), restoring the setting after.

    Sets ``OMP_NUM_THREADS=1`` unless the user set it (read when torch is first imported) and,
    if torch is already imported and the user did not choose, ``torch.set_num_threads(1)``.
    """
    import os
    import sys

    user = "OMP_NUM_THREADS" in os.environ
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch = sys.modules.get("torch")
    old = torch.get_num_threads() if torch is not None and not user else None
    if old is not None:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if old is not None:
            torch.set_num_threads(old)
        if not user:
            os.environ.pop("OMP_NUM_THREADS", None)


def available(spec: PipelineSpec) -> str | None:
    """``None`` if every stage of ``spec`` can be built, else the reason it cannot."""
    try:
        build_pipeline(spec)
    except (ConfigError, CheckpointError, FileNotFoundError) as exc:
        return str(exc)
    return None


def find_training_logs(roots: tuple[Path, ...] | None = None) -> dict[str, Path]:
    """Training-run folders (holding ``log.jsonl``) below ``roots``, labelled by folder name.

    Defaults: the shipped policies' logs (``policies/logs/``; not the v1 ones in
    ``policies/v1/logs/``) and ``runs/`` in the working directory.
    """
    if roots is None:
        from importlib import resources

        roots = (Path(str(resources.files("formctl") / "policies" / "logs")), Path("runs"))
    found: dict[str, Path] = {}
    for root in roots:
        if root.is_dir():
            for log in sorted([*root.rglob("log.jsonl"), *root.rglob("log.jsonl.gz")]):
                found.setdefault(log.parent.name, log.parent)
    return found


def versions() -> dict[str, str]:
    """Versions of Python, formctl, its main dependencies and the git commit (when in a checkout)."""
    import importlib.metadata as md

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("formctl", "numpy", "scipy", "casadi", "control", "qpsolvers", "osqp", "matplotlib", "torch"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    try:
        here = Path(__file__).resolve().parent
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=5)
        if rev.returncode == 0:
            out["git"] = rev.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _rows_table(rows: list[Row], keys: tuple[str, ...]) -> str:
    return table_markdown(rows, keys=keys) if rows else "_no rows_"


def _paper_tables(rows: list[Row]) -> dict[str, str]:
    """Tables III-V from the full-configuration rows of each shipped policy."""

    def full(ctrl: str) -> list[Row]:
        return [r for r in rows if r.spec.get("controller") == ctrl and r.name.startswith("full")]

    keys_34 = ("success", "reward", "steps_success", "time_to_goal", "formation_error")
    keys_5 = ("success", "reward", "steps", "formation_error", "collisions")
    ddpg, td3 = full("residual-ddpg"), full("residual-td3")
    both = [r for r in td3 + ddpg if r.condition == "nominal"]
    return {
        "III": _rows_table(ddpg, keys_34),
        "IV": _rows_table(td3, keys_34),
        "V": _rows_table(both, keys_5),
    }


def _sweep_section(out: Path, settings: ReproduceSettings, spec: PipelineSpec) -> dict[str, Any]:
    """Eq. (9) on the full pipeline and the deviation sweep with and without the gate; saved as JSON."""
    from formctl.analysis.perturbation import check_rollout, deviation_sweep
    from formctl.generators import random_scenario
    from formctl.simulator import simulate
    from formctl.world import build_world

    world = build_world([random_scenario(20_000 + i) for i in range(settings.sweep_episodes)])
    res: dict[str, Any] = {"eq9": {}, "sweep": {}, "gains": {}, "typical_gain": {}, "outside": {}}
    for label, s in (("no filter", replace(spec, filter="none")), ("central filter", replace(spec, filter="central"))):
        why = available(s)
        if why:
            res["eq9"][label] = {"skipped": why}
            continue
        roll = simulate(world, build_pipeline(s), record_stages=True)
        res["eq9"][label] = check_rollout(roll, world, lambda_min=spec.lambda_min).as_dict()
    base = build_pipeline(replace(spec, controller=None, filter="none", noise=False))
    for label, gate, kind in (("min-rule", "min-rule", "random"), ("none", "none", "random"),
                              ("min-rule, bias", "min-rule", "bias")):
        sw = deviation_sweep(world, base, settings.sweep_bounds, draws=settings.sweep_draws, gate=gate, seed=7,
                             residual=kind)
        res["sweep"][label] = sw.rows()
        res["gains"][label] = sw.gains()
        res["typical_gain"][label] = sw.typical_gain()
        outside = sw.outside()
        res.setdefault("where", {})[label] = sw.where_outside(lambda_min=spec.lambda_min)
        res["outside"][label] = {
            "count": len(outside), "runs": sw.max_dev.size,
            "failed": sum(1 for o in outside if not o["success"]),
            "base_failed": sum(1 for o in outside if not o["base_success"]),
            "mean_lambda_outside": float(np.mean([o["mean_lambda"] for o in outside])) if outside else None,
            "mean_lambda_inside": float(sw.mean_lambda.mean()),
        }
    atomic_write_text(out / "perturbation.json", json.dumps(res, indent=2) + "\n")
    return res


def _linear_section(out: Path, settings: ReproduceSettings) -> dict[str, Any]:
    """Linear report per template and the linear-vs-nonlinear comparison; saved as JSON."""
    from formctl.analysis.linear import compare_nonlinear, linear_report, linearize
    from formctl.scenario import FormationSpec

    res: dict[str, Any] = {"report": {}, "compare": {}}
    for shape in ("triangle", "square", "x"):
        offsets = FormationSpec(start=(0, 0), goal=(1, 0), shape=shape).template()
        res["report"][shape] = linear_report(offsets, steps=settings.linear_steps)
        lm = linearize(offsets, point="moving", distance=14.0)
        res["compare"][shape] = [compare_nonlinear(lm, b, settings.linear_steps, draws=settings.linear_draws, seed=1)
                                 for b in (0.02, 0.2, 1.0)]
        res["report"][shape]["poles_moving"] = [[float(z.real), float(z.imag)] for z in lm.sys.poles()]
        res["report"][shape]["poles_goal"] = [
            [float(z.real), float(z.imag)] for z in linearize(offsets, point="goal").sys.poles()
        ]
    # Every registered guidance law, linearised numerically through the real code (square, free space).
    from formctl.analysis.linear import model_summary, pipeline_model
    from formctl.registry import names
    from formctl.scenario import ScenarioConfig
    from formctl.world import build_world

    world = build_world(ScenarioConfig(formations=(FormationSpec(start=(-5.0, 0.0), goal=(5.0, 0.0), shape="square",
                                                                 heading=0.0),)))
    res["laws"] = {}
    for law in names("guidance"):
        spec = PipelineSpec(guidance=law)
        why = available(spec)
        if why:
            res["laws"][law] = {"skipped": why}
            continue
        try:
            sysm = pipeline_model(world, build_pipeline(spec), warmup=5)
            res["laws"][law] = model_summary(sysm, 1, steps=settings.linear_steps)
        except Exception as exc:  # noqa: BLE001 - a law that cannot be differentiated is reported, not fatal
            res["laws"][law] = {"skipped": f"{type(exc).__name__}: {exc}"}
    atomic_write_text(out / "linear.json", json.dumps(res, indent=2) + "\n")
    return res


def _plot_poles(lin: Mapping[str, Any], path: Path) -> Path:
    """Pole map of the linearised loops (from the saved linear.json)."""
    from formctl.analysis.plots import COLORS, _save, plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6), dpi=110)
    t = np.linspace(0, 2 * np.pi, 400)
    for ax, key, title in ((axes[0], "poles_moving", "moving formation (D = 10 m)"),
                           (axes[1], "poles_goal", "final approach (0.5 m)")):
        ax.plot(np.cos(t), np.sin(t), color="0.6", lw=0.8)
        for i, (shape, rep) in enumerate(lin["report"].items()):
            z = np.asarray(rep[key])
            ax.plot(z[:, 0], z[:, 1], "x", ms=9 - 2 * i, mew=2, color=COLORS[i], label=shape)
        ax.set_aspect("equal")
        ax.set_xlim(-0.1, 1.15)
        ax.set_ylim(-0.6, 0.6)
        ax.grid(alpha=0.3)
        ax.set_title(f"closed-loop poles: {title}")
        ax.set_xlabel("Re z")
        ax.set_ylabel("Im z")
        ax.legend(fontsize=8)
    return _save(fig, path)


def _fmt(x: Any, d: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not np.isfinite(x):
        return "inf"
    return f"{x:.{d}f}"


def reproduce(
    out: Path,
    settings: ReproduceSettings = FULL,
    *,
    quick: bool = False,
    logs: Mapping[str, Path] | None = None,
    batch: int = 50,
    overwrite: bool = False,
    log: Callable[[str], None] = print,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
) -> Path:
    """Regenerate the tables and figures into ``out/report.md`` with its PNGs.

    Parameters
    ----------
    out : Path
        Output folder (episodes, tables, JSON results, figures, report).
    settings : ReproduceSettings
    quick : bool
        Recorded in the report (``settings`` carries the sizes).
    logs : mapping of label -> folder, optional
        Training runs for Fig. 1 (default: `find_training_logs`).
    batch : int
        Environments simulated at once.
    overwrite : bool
        Re-run results already in ``out`` (otherwise finished parts are reused).
    log : callable
        Progress messages.
    backend, workers, address
        Where the ablation cells run (`formctl.sweep.executor.run_cells`: local pool or Ray).

    Returns
    -------
    Path
        The report written.
    """
    from formctl.analysis.plots import (
        animate_episode,
        plot_ablation_bars,
        plot_deviation_sweep,
        plot_learning_curves,
        plot_trajectories,
    )
    from formctl.evaluation import evaluate
    from formctl.generators import paper_scenario
    from formctl.io import load_episode

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    started = datetime.now(UTC).isoformat(timespec="seconds")

    td3 = PipelineSpec(controller="residual-td3")
    td3_missing = available(td3)
    controller = "random" if td3_missing else "residual-td3"
    base = PipelineSpec(controller=controller)
    configs = ablation_configs(base, versus="residual-ddpg")
    if td3_missing:
        configs.append(("full-residual-td3", td3))

    t0 = time.perf_counter()
    rows = run_rows(configs, "random", settings.episodes, settings.seeds, out / "episodes", batch=batch,
                    overwrite=overwrite, log=log, backend=backend, workers=workers, address=address)
    verdicts = ablation_verdicts(rows)
    write_table(out, "ablation", rows, verdicts, {"controller": controller, "settings": settings.__dict__})
    timing["tables (episodes)"] = time.perf_counter() - t0

    # The same ablation over the virtual-structure guidance with its own shipped policy.
    t0 = time.perf_counter()
    vspec = PipelineSpec(guidance="virtual", controller="residual-td3-virtual")
    vconfigs = [(n, s) for n, s in ablation_configs(vspec) if n in ("full", "no-projection", "no-gate", "guidance-only")]
    vwhy = available(vspec)
    if vwhy:
        vrows = [Row(n, "nominal", s.as_dict(), skipped=vwhy) for n, s in vconfigs]
    else:
        vrows = run_rows(vconfigs, "random", settings.episodes, settings.seeds, out / "episodes-virtual", batch=batch,
                         overwrite=overwrite, log=log, conditions=("nominal",) if quick else ("nominal", "disturbed"),
                         backend=backend, workers=workers, address=address)
    vverdicts = [v for v in ablation_verdicts(vrows) if v.verdict != "skipped"]
    write_table(out, "ablation_virtual", vrows, vverdicts, {"controller": "residual-td3-virtual", "guidance": "virtual"})
    timing["virtual-guidance ablation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    pert = _sweep_section(out, settings, base)
    timing["bounded-perturbation checks"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    lin = _linear_section(out, settings)
    timing["linear analysis"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    demo_spec = base if not td3_missing else PipelineSpec(controller="random")
    demo_dir = out / "episodes" / "paper-demo"
    meta = {"config": {"scenario": "paper", "pipeline": demo_spec.as_dict(), "seed": settings.seeds[0]}}
    doc = evaluate([paper_scenario()], build_pipeline(demo_spec), [settings.seeds[0]], demo_dir, meta=meta,
                   overwrite=True, progress=False)
    ep_file = demo_dir / doc["episodes"][0]["file"]
    timing["paper-scenario episode"] = time.perf_counter() - t0

    # Figures: from the files saved above only.
    t0 = time.perf_counter()
    figs: dict[str, str] = {}
    episode = load_episode(ep_file)
    figs["trajectories"] = plot_trajectories(episode, out / "fig_trajectories.png",
                                             title=f"paper scenario, {controller} full pipeline").name
    figs["animation"] = animate_episode(episode, out / "fig_episode.gif", stride=settings.gif_stride).name
    saved_rows = _load_rows(out / "ablation.json", rows)
    figs["ablation"] = plot_ablation_bars(saved_rows, out / "fig_ablation.png").name
    saved_pert = json.loads((out / "perturbation.json").read_text())
    figs["deviation"] = plot_deviation_sweep(saved_pert["sweep"], out / "fig_deviation.png").name
    figs["poles"] = _plot_poles(json.loads((out / "linear.json").read_text()), out / "fig_poles.png").name
    runs = dict(logs) if logs is not None else find_training_logs()
    fig1_note = ""
    if runs:
        try:
            figs["learning"] = plot_learning_curves(runs, out / "fig1_learning_curves.png").name
        except (ConfigError, KeyError, OSError) as exc:
            fig1_note = f"skipped: training logs unreadable ({exc})"
    else:
        fig1_note = "skipped: no training logs (log.jsonl) found in formctl/policies/ or runs/; pass --logs"
    timing["figures"] = time.perf_counter() - t0
    total = time.perf_counter() - t_start

    md = _report_markdown(rows, verdicts, pert, lin, figs, fig1_note, timing, total, settings, quick, controller,
                          td3_missing, started, runs, vrows, vverdicts)
    path = out / "report.md"
    atomic_write_text(path, md)
    log(f"wrote {path} ({total:.0f} s)")
    return path


def _load_rows(path: Path, rows: list[Row]) -> list[Row]:
    """Rows re-read from the saved table's episode files (figures come from saved results)."""
    from formctl.io import read_metrics

    doc = json.loads(path.read_text())
    by = {(r.name, r.condition): r for r in rows}
    out = []
    for entry in doc["rows"]:
        r = by[(entry["configuration"], entry["condition"])]
        if r.skipped:
            out.append(r)
            continue
        eps = []
        for folder in sorted({str(Path(e["file"]).parent) for e in r.episodes}):
            eps.extend(read_metrics(path.parent / "episodes" / folder / "metrics.json")["episodes"])
        out.append(replace(r, episodes=eps))
    return out


def _report_markdown(rows, verdicts, pert, lin, figs, fig1_note, timing, total, settings, quick, controller,
                     td3_missing, started, runs, vrows=(), vverdicts=()) -> str:  # noqa: ANN001 - internal
    v = versions()
    paper = _paper_tables(rows)
    L = []  # noqa: N806
    L.append("# formctl reproduction report\n")
    L.append(f"Command: `formctl reproduce{' --quick' if quick else ''}`; started {started}; "
             f"total wall time **{total:.0f} s** ({total / 60:.1f} min).\n")
    L.append(f"Episodes per configuration and condition: {settings.episodes} x {len(settings.seeds)} seed block(s) "
             f"{list(settings.seeds)} (episode seeds s, s+1, ...; random scenarios `random_scenario(seed)`; the "
             "disturbance stream of episode s is `default_rng([1, s])`). Deviation sweep: scenarios 20000+, "
             f"{settings.sweep_episodes} episodes x {settings.sweep_draws} residual draws (seed 7).\n")
    L.append("Versions: " + ", ".join(f"{k} {val}" for k, val in v.items()) + ".\n")
    L.append("Wall time by part: " + ", ".join(f"{k} {t:.1f} s" for k, t in timing.items()) + ".\n")
    if td3_missing:
        L.append(f"> The shipped TD3 policy is not available ({td3_missing}). Tables III-V rows are skipped and the "
                 "Table VI ablation uses the bounded random corrector (`random`, residual uniform within the input "
                 "bounds) as a stand-in: its verdicts test the architecture, not a trained policy.\n")
    else:
        L.append(f"Residual controller of the ablation: `{controller}` (shipped policy; nothing is trained here).\n")
    L.append("Statistics: mean ± std [95 % CI of the mean] over episodes (Wilson interval for success); verdicts "
             "use two-sided Fisher exact (success) or Welch t (other figures) tests at the 5 % level.\n")

    L.append("## Table III: DDPG nominal vs disturbed\n\n" + paper["III"] + "\n")
    L.append("## Table IV: TD3 nominal vs disturbed\n\n" + paper["IV"] + "\n")
    L.append("## Table V: DDPG vs TD3 (nominal)\n\n" + paper["V"] + "\n")
    L.append("## Table VI: ablation (plus the safety filter), nominal and disturbed\n\n"
             "Files: `ablation.csv`, `ablation.json`, `ablation.md`.\n\n" + table_markdown(rows) + "\n")
    L.append("### Verdicts on the paper's claims (formctl's own numbers, nominal rows)\n\n"
             + verdicts_markdown(verdicts) + "\n")
    L.append(f"![ablation]({figs['ablation']})\n")
    L.append("### Table VI over the virtual-structure guidance (`--guidance virtual`, shipped `residual-td3-virtual`)\n\n"
             "Files: `ablation_virtual.csv`, `.json`, `.md`.\n\n" + table_markdown(list(vrows)) + "\n")
    if vverdicts:
        L.append(verdicts_markdown(vverdicts) + "\n")

    L.append("## Fig. 1: learning curves\n")
    if "learning" in figs:
        L.append("Runs: " + ", ".join(f"{k} (`{p}`)" for k, p in runs.items()) + f"\n\n![learning curves]({figs['learning']})\n")
    else:
        L.append(fig1_note + "\n")
    L.append("## Trajectories and animation (paper scenario)\n")
    L.append(f"![trajectories]({figs['trajectories']})\n\nAnimation: [{figs['animation']}]({figs['animation']})\n")

    L.append("## Bounded perturbation (Section V.D, Eq. (9))\n")
    L.append("Eq. (9) checked on every robot-step of the sweep scenarios with the full pipeline "
             "(norms on controls divided by (v_max, omega_max)):\n")
    L.append("| pipeline | robot-steps | Eq. (9) holds | max excess | applied within gate bound | "
             "filter+clip change mean / p95 / max | changed |\n|---|---|---|---|---|---|---|")
    for label, chk in pert["eq9"].items():
        if "skipped" in chk:
            L.append(f"| {label} | - | skipped: {chk['skipped']} | | | | |")
            continue
        fc = chk["filter_change"]
        L.append(f"| {label} | {chk['steps']} | {chk['holds']} | {chk['max_excess']:.2e} | "
                 f"{100 * chk['applied_within']:.1f} % | {fc['mean']:.4f} / {fc['p95']:.4f} / {fc['max']:.4f} | "
                 f"{100 * fc['changed']:.1f} % |")
    L.append("\nDeviation of the perturbed loop (guidance + projection + residual bounded by beta, through the gate) "
             "from the guidance loop started in the same state, no disturbance. `random`: i.i.d. uniform residual; "
             "`bias`: a constant residual of full size beta with random signs per run and robot:\n")
    L.append("| gate | beta | worst max dev m | mean max dev m | worst goal-error growth m | worst / mean form.-error "
             "growth mm | success | mean lambda | within 2x typical gain |\n|---|---|---|---|---|---|---|---|---|")
    for gate, rws in pert["sweep"].items():
        for r in rws:
            L.append(f"| {gate} | {r['beta']:.2f} | {r['max_dev_worst']:.3f} | {r['max_dev_mean']:.3f} | "
                     f"{r['goal_growth_worst']:.3f} | {1000 * r['form_growth_worst']:.2f} / "
                     f"{1000 * r['form_growth_mean']:.2f} | {100 * r['success']:.0f} % | {r['mean_lambda']:.2f} | "
                     f"{100 * r['within_linear']:.0f} % |")
    L.append("\n| gate | gain fit (worst, beta <= 0.25) max dev m | bound (worst) m | typical (median) m | "
             "form.-error fit mm | runs outside | of which failed | mean lambda outside / all |\n|---|---|---|---|---|---|---|---|")
    for gate, g in pert["gains"].items():
        o = pert["outside"][gate]
        L.append(f"| {gate} | {_fmt(g['max_dev']['fit'], 2)} | {_fmt(g['max_dev']['bound'], 2)} | "
                 f"{_fmt(pert['typical_gain'][gate], 2)} | {_fmt(1000 * g['form_growth']['fit'], 2)} | "
                 f"{o['count']} / {o['runs']} | {o['failed']} | {_fmt(o['mean_lambda_outside'], 2)} / "
                 f"{_fmt(o['mean_lambda_inside'], 2)} |")
    L.append("\nWhere the runs outside leave the linear regime (first step beyond 2x the typical gain x beta):\n")
    L.append("| gate | exits | median lambda | gate at floor | median obstacle clearance m (all steps) | within 1 m of a "
             "margin (all steps) | median goal distance m |\n|---|---|---|---|---|---|---|")
    for gate, w in pert.get("where", {}).items():
        if not w.get("count"):
            L.append(f"| {gate} | 0 | - | - | - | - | - |")
            continue
        L.append(f"| {gate} | {w['count']} | {w['median_lambda']:.2f} | {100 * w['at_floor']:.0f} % | "
                 f"{w['median_clearance']:.2f} ({w['median_clearance_all_steps']:.2f}) | {100 * w['near_obstacle']:.0f} % "
                 f"({100 * w['near_obstacle_all_steps']:.0f} %) | "
                 f"{w['median_goal_distance']:.2f} |")
    L.append(f"\n![deviation]({figs['deviation']})\n")

    L.append("## Closed-loop linear analysis (casadi + python-control)\n")
    L.append("One formation in free space, paper guidance + unicycle tracking + Kabsch projection (alpha = 0.8), "
             "input: residual in units of (v_max, omega_max), outputs: centroid along/cross-track error and the "
             f"shape error (offsets from the Kabsch slots). Finite-horizon gains over {settings.linear_steps} steps.\n")
    L.append("| template | point | marginal poles | slowest stable |z| (wn rad/s, zeta) | cross peak / rms / Hinf | "
             "shape peak / rms / Hinf | along peak / Hinf |\n|---|---|---|---|---|---|---|")
    for shape, rep in lin["report"].items():
        for point in ("moving", "goal"):
            e = rep[point]
            stable = [s for s in e["slowest"] if np.hypot(*s["z"]) < 1 - 1e-9]
            sl = stable[0] if stable else None
            sl_txt = f"{np.hypot(*sl['z']):.4f} ({_fmt(sl['wn'], 3)}, {_fmt(sl['zeta'], 2)})" if sl else "-"
            L.append(f"| {shape} | {point} ({e['distance']:g} m) | {e['marginal']} | {sl_txt} | "
                     f"{_fmt(e['cross']['peak'])} / {_fmt(e['cross']['rms'])} / {_fmt(e['cross']['hinf'])} | "
                     f"{_fmt(e['shape']['peak'])} / {_fmt(e['shape']['rms'])} / {_fmt(e['shape']['hinf'])} | "
                     f"{_fmt(e['along']['peak'])} / {_fmt(e['along']['hinf'])} |")
    L.append("\nLinear prediction against the nonlinear closed loop driven by the same i.i.d. residuals "
             f"(moving point, D = 14 m, {settings.linear_steps} steps):\n")
    L.append("| template | beta | cross rms nonlinear / linear m | cross worst / peak bound m | shape rms nonlinear / "
             "linear m | relative trajectory difference |\n|---|---|---|---|---|---|")
    for shape, cmps in lin["compare"].items():
        for c in cmps:
            L.append(f"| {shape} | {c['beta']:.2f} | {c['cross_rms']:.4f} / {c['cross_rms_linear']:.4f} | "
                     f"{c['cross_worst']:.4f} / {c['cross_peak_bound']:.4f} | {c['shape_rms']:.4f} / "
                     f"{c['shape_rms_linear']:.4f} | {100 * c['rel_diff']:.1f} % |")
    n_by = {"triangle": 3, "square": 4, "x": 5}
    pred = {s: lin["report"][s]["moving"]["shape"]["rms"] / np.sqrt(n_by.get(s, 4)) for s in lin["report"]}
    fg = pert["gains"].get("none", {}).get("form_growth", {}).get("fit")
    L.append("\nComparison with the measured gains: the linear per-robot RMS shape error per unit beta is "
             + ", ".join(f"{s} {1000 * p:.1f} mm" for s, p in pred.items())
             + f"; the deviation sweep (all formations, obstacles, lambda = 1) measured a worst-case formation-error "
               f"growth of {_fmt(1000 * fg if fg is not None else None, 1)} mm per unit beta.\n")
    along = float(np.mean([rep["goal"]["along"]["peak"] for rep in lin["report"].values()]))
    r_goal, lam_floor = 0.18, 0.2
    beta_crit = r_goal / (lam_floor * along)
    bias_rows = pert["sweep"].get("min-rule, bias", [])
    L.append(f"\nAt the goal the gate sits at its floor lambda_min = {lam_floor}, and a residual that does not average out "
             f"(a bias) can leave the centroid offset by lambda_min x beta x {along:.2f} m when every robot is biased the same way (the along-track gain of the "
             f"final-approach model, equal to its DC gain v_max / k_p), so the evaluation radius {r_goal} m is out of "
             f"reach for beta > {beta_crit:.2f} in that worst case. Measured success with the random-sign bias residual: "
             + ", ".join(f"beta {r['beta']:.2f}: {100 * r['success']:.0f} %" for r in bias_rows) + ".\n")
    L.append("\nEvery registered guidance law linearised numerically through the real code (central differences of "
             "one pipeline step: guidance with its state held at the reference, clip, unicycle, Kabsch projection), "
             f"square formation in free space after 5 steps, gains over {settings.linear_steps} steps:\n")
    L.append("| guidance | marginal poles | unstable | slowest stable abs(z) | shape peak / rms / Hinf | centroid peak / Hinf |"
             "\n|---|---|---|---|---|---|")
    for law, m in lin.get("laws", {}).items():
        if "skipped" in m:
            L.append(f"| {law} | skipped: {m['skipped']} | | | | |")
            continue
        L.append(f"| {law} | {m['marginal']} | {m['unstable']} | {_fmt(m['slowest_stable'], 4)} | "
                 f"{_fmt(m['shape_peak'])} / {_fmt(m['shape_rms'])} / {_fmt(m['shape_hinf'])} | "
                 f"{_fmt(m['centroid_peak'])} / {_fmt(m['centroid_hinf'])} |")
    L.append(f"\n![poles]({figs['poles']})\n")
    return "\n".join(L) + "\n"
