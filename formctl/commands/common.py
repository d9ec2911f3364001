"""Flags shared by every subcommand (same names everywhere) and the summary table they print.

Evaluation itself is library code: `formctl.evaluation`.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from formctl.builder import FILTER_MODES, GATE_MODES, PROJECTION_MODES, PipelineSpec
from formctl.errors import ConfigError

__all__ = [
    "MAX_EPISODES",
    "CONDITIONS",
    "parse_conditions",
    "seed_int",
    "positive_int",
    "check_common_args",
    "add_scenario_arg",
    "add_pipeline_args",
    "add_episode_args",
    "spec_from_args",
    "format_table",
]


#: Default ceiling of ``--episodes`` (raise it with ``--max-episodes``): past it a typo fills the disk.
MAX_EPISODES = 10_000


def seed_int(text: str) -> int:
    """argparse type of a seed: an integer in [0, 2**32)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"seeds are integers in [0, 2**32), got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type of a count: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


#: The evaluation conditions: ``disturbed`` is the paper's Gaussian disturbance.
CONDITIONS = ("nominal", "disturbed")


def parse_conditions(text: str, flag: str = "--conditions") -> list[str]:
    """The conditions of a comma list (``nominal,disturbed``), in order, each once.

    Raises
    ------
    ConfigError
        For an unknown condition (the message names it and the valid ones) or an empty list.
    """
    conds = list(dict.fromkeys(c.strip() for c in text.split(",") if c.strip()))
    for c in conds:
        if c not in CONDITIONS:
            raise ConfigError(f"{flag}: unknown condition {c!r}; choose from {', '.join(CONDITIONS)}")
    if not conds:
        raise ConfigError(f"{flag}: give at least one of {', '.join(CONDITIONS)}")
    return conds


SCENARIO_HELP = "scenario: a TOML path, or a preset: paper, random (one random scenario per episode), random:SEED"


def add_scenario_arg(p: argparse.ArgumentParser, default: str | None = None) -> None:
    """``--scenario`` (every subcommand's spelling) plus the deprecated positional ``SCENARIO``."""
    p.add_argument("--scenario", default=default, help=SCENARIO_HELP + ("" if default else " (required)"))
    p.add_argument("scenario_pos", nargs="?", default=None, metavar="SCENARIO",
                   help="deprecated spelling of --scenario, still accepted")


def _resolve_scenario(args: argparse.Namespace) -> None:
    pos = getattr(args, "scenario_pos", None)
    if pos is not None:
        if args.scenario_default != args.scenario and args.scenario != pos:
            raise ConfigError(f"--scenario: given twice ({pos!r} and --scenario {args.scenario!r})")
        if sys.stderr.isatty():
            print(f"formctl: note: the positional SCENARIO is deprecated; write --scenario {pos}", file=sys.stderr)
        args.scenario = pos
    if hasattr(args, "scenario_pos") and args.scenario is None:
        raise ConfigError("--scenario: required (a TOML path or a preset: paper, random)")


def check_common_args(args: argparse.Namespace) -> None:
    """Checks across flags, run for every subcommand before it starts (one-line `ConfigError`)."""
    _resolve_scenario(args)
    for flag in ("out", "resume"):
        value = getattr(args, flag, None)
        if isinstance(value, str) and not value.strip():
            raise ConfigError(f"--{flag}: empty path; name a folder")
    episodes, limit = getattr(args, "episodes", None), getattr(args, "max_episodes", None)
    if isinstance(episodes, int) and limit is not None and episodes > limit:
        raise ConfigError(f"--episodes: {episodes} is above the limit of {limit} (each episode is a file); "
                          f"pass --max-episodes {episodes} to go on")
    if getattr(args, "solver", None) is not None and getattr(args, "filter", "none") == "none":
        raise ConfigError(f"--solver: {args.solver!r} is only used by a safety filter; add --filter central or "
                          "--filter decentral")


def add_pipeline_args(p: argparse.ArgumentParser) -> None:
    """``--guidance --controller --filter --solver --projection --alpha --gate --noise``."""
    p.add_argument("--guidance", default="paper", help="guidance law: paper, virtual, nmpc")
    p.add_argument("--controller", default=None, help="residual corrector name (residual-td3, ...) or checkpoint path")
    p.add_argument("--filter", default="none", choices=FILTER_MODES, help="CBF-QP safety filter")
    p.add_argument("--solver", default=None, help="QP backend of the filter (qpsolvers name)")
    p.add_argument("--projection", default="state", choices=PROJECTION_MODES, help="Kabsch projection mode")
    p.add_argument("--alpha", type=float, default=0.8, help="projection fraction in [0, 1]")
    p.add_argument("--gate", default="min-rule", choices=GATE_MODES,
                   help="residual gate (none: lambda = 1; goal-fade, fade, shield, no-regret: formctl's safeguards)")
    p.add_argument("--noise", action="store_true", help="the paper's Gaussian disturbance")


def add_episode_args(p: argparse.ArgumentParser, *, default_out: str | None = None) -> None:
    """``--episodes --seed --out --batch --overwrite``."""
    p.add_argument("--episodes", type=positive_int, default=1, help="number of episodes")
    p.add_argument("--max-episodes", type=positive_int, default=MAX_EPISODES,
                   help="refuse --episodes above this (a guard against typos)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of episode 0 (episode i uses seed + i)")
    p.add_argument("--out", default=default_out, required=default_out is None, help="output folder")
    p.add_argument("--batch", type=positive_int, default=50, help="environments simulated at once")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a run of other settings in --out (deletes only the files its manifest lists)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (also hidden when stderr is not a terminal)")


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
