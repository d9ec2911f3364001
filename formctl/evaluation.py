"""Evaluation as a library: run episodes of a pipeline over scenarios, resumably, with files.

The CLI subcommands (`formctl.commands`) and the analysis drivers (`formctl.analysis.ablation`,
`formctl.analysis.report`) all evaluate through `evaluate`.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from formctl.errors import ConfigError
from formctl.generators import random_scenario
from formctl.io import save_episode, strict_json, write_metrics
from formctl.metrics import summarize
from formctl.pipeline import Pipeline
from formctl.runfolder import RunFolder, episode_names, fingerprint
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
    command: str = "evaluate",
    outputs: Sequence[str] = (),
) -> dict[str, Any]:
    """Run one episode per config in chunks, saving each `.npz` file the moment its episode ends.

    ``out`` is a run folder formctl owns (`formctl.runfolder.RunFolder`): its ``manifest.json``
    is written before anything is simulated (so an unwritable folder fails at once) and lists
    every file of the run. Giving the same run again resumes it: each finished episode file is
    verified (size, SHA-256, loads) before it counts, a bad one is simulated again, and a
    finished run just returns its results. A folder holding a run of other settings or of a
    changed scenario is refused unless ``overwrite`` (which deletes only the files its manifest
    lists); a folder holding files formctl did not write is always refused.

    Parameters
    ----------
    configs : sequence of ScenarioConfig
        One scenario per episode; a chunk must share its formation set (`build_world`).
    pipeline : Pipeline
    seeds : sequence of int
        Seed of every episode (its disturbance stream, `noise_rng`).
    out : Path or None
        Folder for the episode files and ``metrics.json``; None keeps nothing on disk.
    batch : int
        Environments simulated at once (>= 1); it does not change any episode's numbers.
    meta : dict, optional
        Extra entries of ``metrics.json``; with the seeds, horizon, goal radius and the
        scenario fingerprint they are the run's settings.
    overwrite : bool
        Replace a run of other settings in ``out``.
    progress : bool
        Show a progress bar (one tick per finished episode, with an ETA; hidden when stderr
        is not a terminal).
    horizon : int, optional
        Steps per episode (default: the scenario's).
    goal_radius : float, optional
        Success radius, metres (default: the scenario's).
    command : str
        Name of the command that owns ``out`` (recorded in the manifest).
    outputs : sequence of str
        Other files the caller will write into ``out`` (listed in the manifest as formctl's).

    Returns
    -------
    dict
        The ``metrics.json`` document.
    """
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ConfigError(f"--batch: must be an integer >= 1, got {batch!r}")
    if len(configs) != len(seeds):
        raise ConfigError(f"evaluate: {len(configs)} scenarios but {len(seeds)} seeds")
    meta = dict(meta or {})
    names = episode_names(len(seeds))
    folder: RunFolder | None = None
    if out is not None:
        settings = {"meta": meta, "seeds": [int(s) for s in seeds], "horizon": horizon, "goal_radius": goal_radius}
        folder = RunFolder(out, command, settings, fingerprint(list(configs)), [*names, "metrics.json", *outputs],
                           overwrite=overwrite)
        for line in folder.repaired:
            print(f"formctl: {out / line.split(' ', 1)[0]} failed verification "
                  f"({line.split(' ', 1)[1][1:-1]}); simulating it again", file=sys.stderr)
    names_done = set(folder.done) if folder is not None else set()
    results: dict[int, dict[str, Any]] = {}
    for i, name in enumerate(names):
        if name in names_done and isinstance(folder.done[name].get("metrics"), dict):  # type: ignore[union-attr]
            results[i] = {"file": name, **folder.done[name]["metrics"]}  # type: ignore[union-attr]
    todo = [i for i in range(len(seeds)) if i not in results]
    bar = tqdm(total=len(seeds), initial=len(results), desc="episodes", unit="ep",
               disable=None if progress else True, mininterval=0.5)
    for start in range(0, len(todo), batch):
        idx = todo[start : start + batch]
        world = build_world([configs[i] for i in idx])
        if goal_radius is not None:
            world = world.with_goal_radius(goal_radius)
        rngs = [noise_rng(seeds[i]) for i in idx]
        saved: set[int] = set()

        def finish(envs: Any, roll: Any, idx: list[int] = idx, world: Any = world, saved: set[int] = saved) -> None:
            for j in (int(e) for e in envs):
                i = idx[j]
                entry = {"file": names[i], "seed": int(seeds[i]), "scenario": configs[i].scenario.name}
                entry.update(roll.episode(j))
                entry = strict_json(entry)
                if folder is not None:
                    k = int(roll.steps[j])
                    save_episode(folder.path / names[i], roll.poses[j, : k + 1], roll.controls[j, :k], world, env=j,
                                 alpha=pipeline.alpha, seed=int(seeds[i]))
                    folder.finished(names[i], metrics={k2: v for k2, v in entry.items() if k2 != "file"})
                results[i] = entry
                saved.add(j)
                bar.update(1)

        roll = simulate(world, pipeline, rng=rngs, record=out is not None, horizon=horizon, on_finish=finish)
        finish([j for j in range(len(idx)) if j not in saved], roll)
    bar.close()
    episodes = [results[i] for i in range(len(seeds))]
    if folder is None:
        return strict_json({"episodes": episodes, "summary": summarize(episodes), **meta})
    doc = write_metrics(folder.path / "metrics.json", episodes, {**meta, "complete": True})
    folder.close(complete=True)
    return doc
