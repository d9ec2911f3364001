"""``formctl plot SOURCE``: draw a run folder, one episode file, or a scenario before running.

``SOURCE`` is a run folder (one PNG per episode, or the first ``--episodes N``), an episode
``.npz`` file, or a scenario (a preset, a TOML path, ``random:SEED``, ``family:NAME[:SIZE]``).
Every picture has a legend: formation names and colours, start and goal markers, the goal radius
and the obstacle margin d_safe. ``--animate`` writes a GIF instead (episodes only).
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, field
from pathlib import Path

from formctl.commands.common import positive_int, seed_int
from formctl.errors import ConfigError

__all__ = ["Drawn", "plot_source", "add_parser", "main"]


@dataclass
class Drawn:
    """What `plot_source` wrote: the files and, per file, the legend entries of its figure."""

    files: list[Path] = field(default_factory=list)
    labels: list[list[str]] = field(default_factory=list)


def _run_episodes(folder: Path, first: int | None) -> list[Path]:
    files = sorted(folder.glob("episode_*.npz"))
    if not files:
        raise ConfigError(f"{folder}: no episode_*.npz files; not a run folder (run `formctl run --out {folder}` first)")
    return files[:first] if first else files


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or "scenario"


def _check_suffix(out: Path, animate: bool) -> Path:
    want = ".gif" if animate else ".png"
    if out.suffix == "":
        return out.with_suffix(want)
    if out.suffix.lower() != want:
        raise ConfigError(f"--out: {out} should end in {want}" + (" with --animate" if animate else
                                                                   " (add --animate for a GIF)"))
    return out


def plot_source(source: str, out: str | Path | None = None, *, animate: bool = False, episodes: int | None = None,
                seed: int = 0, dpi: int = 110) -> Drawn:
    """Draw ``source`` (a run folder, an episode ``.npz`` or a scenario) and return what was written.

    Parameters
    ----------
    source : str
        Run folder, episode file, or scenario source (`formctl.evaluation.scenario_configs`).
    out : path, optional
        The PNG (GIF with ``animate``) to write; for a run folder, the folder for one picture
        per episode. Default: ``out/plots/<name>.png`` or ``out/plots/<run folder name>/``.
    animate : bool
        A GIF of the episode instead of a PNG (not for a scenario: it has not moved yet).
    episodes : int, optional
        Draw only the first ``episodes`` episodes of a run folder.
    seed : int
        Seed of a ``random`` or ``family:`` scenario.
    dpi : int
        Resolution of the PNGs.

    Raises
    ------
    ConfigError
        For a source that is none of the three, or an ``--out`` of the wrong kind.
    """
    import matplotlib.pyplot as plt

    from formctl.analysis.plots import (
        animate_episode,
        draw_trajectories,
        legend_labels,
        scenario_episode,
        scene_legend,
    )
    from formctl.io import load_episode

    path = Path(source)
    ext = ".gif" if animate else ".png"
    if path.is_dir():
        eps = [(f.stem, load_episode(f)) for f in _run_episodes(path, episodes)]
        folder = Path(out) if out is not None else Path("out") / "plots" / _safe(path.resolve().name)
        if folder.exists() and not folder.is_dir():
            raise ConfigError(f"--out: {folder} is a file; for a run folder --out names a folder")
        targets = [folder / f"{stem}{ext}" for stem, _ in eps]
        title = f"{path.name}/"
    else:
        if path.suffix == ".npz" or path.is_file() and path.suffix != ".toml":
            if not path.is_file():
                raise ConfigError(f"{source}: no such episode file")
            ep = load_episode(path)
            stem = path.stem if path.parent.name in ("", ".") else f"{_safe(path.parent.name)}-{path.stem}"
        else:
            from formctl.evaluation import scenario_configs

            if animate:
                raise ConfigError(f"--animate: {source} is a scenario, which has no motion yet; "
                                  "run it (formctl run) and animate an episode")
            ep = scenario_episode(scenario_configs(source, 1, seed)[0])
            stem = _safe(str(ep["scenario"]))
        eps = [(stem, ep)]
        default = Path("out") / "plots" / f"{stem}{ext}"
        targets = [_check_suffix(Path(out), animate) if out is not None else default]
        title = ""
    drawn = Drawn()
    for (stem, ep), target in zip(eps, targets):
        target.parent.mkdir(parents=True, exist_ok=True)
        if animate:
            animate_episode(ep, target)
            drawn.labels.append(scene_legend(ep))
        else:
            t = f"{title}{stem}: " if title else None
            fig = draw_trajectories(ep, dpi=dpi, title=None if t is None else _episode_title(t, ep))
            fig.savefig(target, bbox_inches="tight", pad_inches=0.1)
            drawn.labels.append(legend_labels(fig))
            plt.close(fig)
        drawn.files.append(target)
    return drawn


def _episode_title(prefix: str, ep: dict) -> str:
    k = len(ep["poses"]) - 1
    name = str(ep["scenario"]) if "scenario" in ep else ""
    return f"{prefix}{name + ', ' if name else ''}{k} steps ({k * float(ep['dt']):.1f} s)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``plot``."""
    p = sub.add_parser("plot", help="draw a run folder, an episode file, or a scenario before running")
    p.add_argument("source", metavar="RUN_DIR|EPISODE.npz|SCENARIO",
                   help="a run folder, one episode file, or a scenario: a preset (paper, random), a TOML path, "
                        "random:SEED, family:NAME[:SIZE]")
    p.add_argument("--out", default=None,
                   help="PNG (GIF with --animate) to write; a folder for a run folder "
                        "(default: out/plots/NAME.png, or out/plots/RUN_NAME/)")
    p.add_argument("--animate", action="store_true", help="a GIF of the episode(s) instead of a PNG")
    p.add_argument("--episodes", type=positive_int, default=None,
                   help="draw only the first N episodes of a run folder (default: all)")
    p.add_argument("--seed", type=seed_int, default=0,
                   help="seed of a random or family: scenario: the one episode 0 of `formctl run --seed` draws")
    p.add_argument("--dpi", type=positive_int, default=110, help="resolution of the PNGs")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Draw ``args.source``; print the files written."""
    drawn = plot_source(args.source, args.out, animate=args.animate, episodes=args.episodes, seed=args.seed,
                        dpi=args.dpi)
    for f in drawn.files:
        print(f"wrote {f}")
    return 0
