"""Flags and helpers shared by every subcommand (same names everywhere)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from formctl.builder import FILTER_MODES, PROJECTION_MODES, PipelineSpec
from formctl.errors import ConfigError
from formctl.generators import random_scenario
from formctl.io import read_metrics, save_episode, write_metrics
from formctl.pipeline import Pipeline
from formctl.scenario import ScenarioConfig, load_scenario
from formctl.simulator import simulate
from formctl.world import build_world

__all__ = [
    "add_pipeline_args",
    "add_episode_args",
    "spec_from_args",
    "scenario_configs",
    "evaluate",
    "format_table",
]


def add_pipeline_args(p: argparse.ArgumentParser) -> None:
    """``--guidance --controller --filter --solver --projection --alpha --gate --noise``."""
    p.add_argument("--guidance", default="paper", help="guidance law: paper, virtual, nmpc")
    p.add_argument("--controller", default=None, help="residual corrector name (residual-td3, ...) or checkpoint path")
    p.add_argument("--filter", default="none", choices=FILTER_MODES, help="CBF-QP safety filter")
    p.add_argument("--solver", default=None, help="QP backend of the filter (qpsolvers name)")
    p.add_argument("--projection", default="state", choices=PROJECTION_MODES, help="Kabsch projection mode")
    p.add_argument("--alpha", type=float, default=0.8, help="projection fraction in [0, 1]")
    p.add_argument("--gate", default="min-rule", choices=("min-rule", "none"), help="residual gate (none: lambda = 1)")
    p.add_argument("--noise", action="store_true", help="the paper's Gaussian disturbance")


def add_episode_args(p: argparse.ArgumentParser, *, default_out: str | None = None) -> None:
    """``--episodes --seed --out --batch --overwrite``."""
    p.add_argument("--episodes", type=int, default=1, help="number of episodes")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0 (episode i uses seed + i)")
    p.add_argument("--out", default=default_out, required=default_out is None, help="output folder")
    p.add_argument("--batch", type=int, default=50, help="environments simulated at once")
    p.add_argument("--overwrite", action="store_true", help="replace results already in --out")


def spec_from_args(args: argparse.Namespace) -> PipelineSpec:
    """The `PipelineSpec` named by the shared flags."""
    return PipelineSpec(
        guidance=args.guidance,
        controller=args.controller,
        filter=args.filter,
        solver=args.solver,
        projection=args.projection,
        alpha=args.alpha,
        noise=args.noise,
        gate=args.gate,
    )


def scenario_configs(source: str, episodes: int, seed: int) -> list[ScenarioConfig]:
    """One scenario per episode: ``random`` draws ``random_scenario(seed + i)``; anything else repeats one."""
    if episodes < 1:
        raise ConfigError(f"--episodes: must be >= 1, got {episodes}")
    if source == "random":
        return [random_scenario(seed + i) for i in range(episodes)]
    cfg = load_scenario(source)
    return [cfg] * episodes


def noise_rng(seed: int) -> np.random.Generator:
    """The disturbance stream of the episode with ``seed`` (independent of the scenario draw)."""
    return np.random.default_rng([1, int(seed)])


def evaluate(
    configs: Sequence[ScenarioConfig],
    pipeline: Pipeline,
    seeds: Sequence[int],
    out: Path | None,
    *,
    batch: int = 50,
    meta: dict[str, Any] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    horizon: int | None = None,
    goal_radius: float | None = None,
) -> dict[str, Any]:
    """Run one episode per config in chunks, saving `.npz` files and ``metrics.json`` as it goes.

    Resumable: if ``out`` holds an unfinished run with the same ``meta``, its finished
    episodes are kept and the rest are run. A finished run in ``out`` with other settings is
    refused unless ``overwrite``.

    Returns
    -------
    dict
        The ``metrics.json`` document.
    """
    meta = dict(meta or {})
    episodes: list[dict[str, Any]] = []
    mpath = out / "metrics.json" if out is not None else None
    if mpath is not None and mpath.exists():
        old = read_metrics(mpath)
        same = old.get("config") == json.loads(json.dumps(meta.get("config")))
        if same and not old.get("complete", True):
            episodes = [e for e in old["episodes"] if (out / e["file"]).exists()]
        elif not overwrite:
            raise ConfigError(f"--out: {out} already holds results; pass --overwrite or choose another folder")
    done = {e["seed"] for e in episodes}
    todo = [i for i, s in enumerate(seeds) if s not in done]
    bar = tqdm(total=len(seeds), initial=len(seeds) - len(todo), desc="episodes", unit="ep", disable=not progress)
    for start in range(0, len(todo), batch):
        idx = todo[start : start + batch]
        world = build_world([configs[i] for i in idx])
        if goal_radius is not None:
            world = world.with_goal_radius(goal_radius)
        rngs = [noise_rng(seeds[i]) for i in idx]
        roll = simulate(world, pipeline, rng=rngs, record=out is not None, horizon=horizon)
        for j, i in enumerate(idx):
            entry = {"file": f"episode_{i:03d}.npz", "seed": int(seeds[i]), "scenario": configs[i].scenario.name}
            entry.update(roll.episode(j))
            if out is not None:
                k = int(roll.steps[j])
                save_episode(out / entry["file"], roll.poses[j, : k + 1], roll.controls[j, :k], world, env=j,
                             alpha=pipeline.alpha, seed=int(seeds[i]))
            episodes.append(entry)
        episodes.sort(key=lambda e: e["file"])
        if mpath is not None:
            write_metrics(mpath, episodes, {**meta, "complete": len(episodes) == len(seeds)})
        bar.update(len(idx))
    bar.close()
    if mpath is not None:
        return write_metrics(mpath, episodes, {**meta, "complete": True})
    from formctl.metrics import summarize

    return {"episodes": episodes, "summary": summarize(episodes), **meta}


TABLE_KEYS = (
    ("success", "success %", 100.0),
    ("reward", "reward", 1.0),
    ("steps", "steps", 1.0),
    ("time_to_goal", "time to goal s", 1.0),
    ("formation_error", "form. err m", 1.0),
    ("collisions", "collisions/ep", 1.0),
    ("safety_violations", "violations/ep", 1.0),
    ("filter_fallbacks", "fallbacks/ep", 1.0),
)


def format_table(rows: dict[str, dict[str, Any]]) -> str:
    """A plain-text table, one row per named summary (mean ± std)."""
    header = ["setting"] + [t for _, t, _ in TABLE_KEYS]
    lines = [header]
    for name, summary in rows.items():
        cells = [name]
        for key, _, scale in TABLE_KEYS:
            s = summary.get(key)
            if not s or s.get("mean") is None:
                cells.append("-")
            else:
                prec = 3 if key == "formation_error" else 1
                cells.append(f"{s['mean'] * scale:.{prec}f} ± {s['std'] * scale:.{prec}f}")
        lines.append(cells)
    widths = [max(len(r[c]) for r in lines) for c in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)) for r in lines)
