"""Evaluation as a library: run episodes of a pipeline over scenarios, resumably, with files.

The CLI subcommands (`formctl.commands`) and the analysis drivers (`formctl.analysis.ablation`,
`formctl.analysis.report`) all evaluate through `evaluate`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from formctl.errors import ConfigError
from formctl.generators import random_scenario
from formctl.io import read_metrics, save_episode, write_metrics
from formctl.metrics import summarize
from formctl.pipeline import Pipeline
from formctl.scenario import ScenarioConfig, load_scenario
from formctl.simulator import simulate
from formctl.world import build_world

__all__ = ["scenario_configs", "noise_rng", "evaluate"]


def scenario_configs(source: str, episodes: int, seed: int) -> list[ScenarioConfig]:
    """One scenario per episode: ``random`` draws ``random_scenario(seed + i)``, ``family:NAME[:SIZE]``
    draws that family (`formctl.families`) with seed ``seed + i``; anything else repeats one.

    ``source`` is a preset name or a TOML path (`load_scenario`), ``episodes`` the count (>= 1)
    and ``seed`` the seed of episode 0.
    """
    if episodes < 1:
        raise ConfigError(f"--episodes: must be >= 1, got {episodes}")
    if source == "random":
        return [random_scenario(seed + i) for i in range(episodes)]
    if source.startswith("family:"):
        from formctl.families import family_configs

        return family_configs(source, episodes, seed)
    cfg = load_scenario(source)
    return [cfg] * episodes


def noise_rng(seed: int) -> np.random.Generator:
    """The disturbance stream of the episode with ``seed`` (independent of the scenario draw): ``default_rng([1, seed])``."""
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

    Parameters
    ----------
    configs : sequence of ScenarioConfig
        One scenario per episode; a chunk must share its formation set (`build_world`).
    pipeline : Pipeline
    seeds : sequence of int
        Seed of every episode (its disturbance stream, `noise_rng`, and its key when resuming).
    out : Path or None
        Folder for the episode files and ``metrics.json``; None keeps nothing on disk.
    batch : int
        Environments simulated at once.
    meta : dict, optional
        Extra entries of ``metrics.json`` (``config`` identifies the run when resuming).
    overwrite : bool
        Replace a finished run with other settings in ``out``.
    progress : bool
        Show a progress bar.
    horizon : int, optional
        Steps per episode (default: the scenario's).
    goal_radius : float, optional
        Success radius, metres (default: the scenario's).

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
    return {"episodes": episodes, "summary": summarize(episodes), **meta}
