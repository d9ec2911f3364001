"""Cells shared by the sweep and the analysis drivers: one `formctl.evaluation.evaluate` run folder each.

A cell's folder is finished when its ``metrics.json`` is complete and its ``config`` matches; a
finished folder is reused untouched, an unfinished one with the same config resumes (its finished
episodes are kept), and one with another config is replaced (the folder belongs to the study).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from formctl.builder import PipelineSpec, build_pipeline
from formctl.evaluation import evaluate, scenario_configs
from formctl.io import read_metrics

__all__ = ["cell_config", "finished_episodes", "evaluate_cell"]


def cell_config(spec: dict[str, Any], scenario: str, episodes: int, seed: int,
                horizon: int | None = None) -> dict[str, Any]:
    """The ``config`` entry of a cell's ``metrics.json`` (what identifies it when resuming).

    Parameters
    ----------
    spec : dict
        `PipelineSpec.as_dict` of the cell.
    scenario : str
        Preset, TOML path or ``random``.
    episodes : int
        Episodes of the seed block.
    seed : int
        Seed of the block's first episode.
    horizon : int, optional
        Steps per episode (None: the scenario's).
    """
    return {"scenario": scenario, "pipeline": dict(spec), "seed": int(seed), "episodes": int(episodes),
            "horizon": horizon}


def _doc(folder: Path) -> dict[str, Any] | None:
    mpath = folder / "metrics.json"
    if not mpath.exists():
        return None
    try:
        return read_metrics(mpath)
    except (OSError, ValueError):  # a torn or foreign file: the cell is not finished
        return None


def finished_episodes(folder: str | Path, config: dict[str, Any]) -> list[dict[str, Any]] | None:
    """The episodes of ``folder`` if it holds a complete run with ``config``, else None.

    Parameters
    ----------
    folder : path
        The cell's run folder.
    config : dict
        Its `cell_config`.
    """
    doc = _doc(Path(folder))
    if doc is not None and doc.get("complete", True) and doc.get("config") == json.loads(json.dumps(config)):
        return doc["episodes"]
    return None


def evaluate_cell(
    folder: str,
    spec: dict[str, Any],
    scenario: str,
    episodes: int,
    seed: int,
    *,
    horizon: int | None = None,
    batch: int = 50,
    overwrite: bool = False,
) -> list[dict[str, Any]]:
    """Run (or resume, or reuse) one seed block of one pipeline in ``folder``; returns its episode entries.

    Parameters
    ----------
    folder : str
        Run folder (episode files and ``metrics.json``).
    spec : dict
        `PipelineSpec` fields; the stages are built fresh here (seeded correctors restart).
    scenario : str
        Preset, TOML path or ``random`` (episode ``i`` draws ``random_scenario(seed + i)``).
    episodes : int
        Episodes of the block; their seeds are ``seed, seed + 1, ...``.
    seed : int
        First episode seed.
    horizon : int, optional
        Steps per episode (default: the scenario's).
    batch : int
        Environments simulated at once.
    overwrite : bool
        Re-run even a finished folder.
    """
    out = Path(folder)
    config = cell_config(spec, scenario, episodes, seed, horizon)
    if not overwrite:
        eps = finished_episodes(out, config)
        if eps is not None:
            return eps
    doc = _doc(out)
    stale = doc is not None and (doc.get("complete", True) or doc.get("config") != json.loads(json.dumps(config)))
    pipeline = build_pipeline(PipelineSpec(**spec))
    cfgs = scenario_configs(scenario, episodes, int(seed))
    seeds = [int(seed) + i for i in range(episodes)]
    res = evaluate(cfgs, pipeline, seeds, out, batch=batch, meta={"config": config}, overwrite=overwrite or stale,
                   progress=False, horizon=horizon)
    return res["episodes"]
