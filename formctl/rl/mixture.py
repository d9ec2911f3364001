"""Training on a mixture of scenario sources: parsing, sub-batches, seeds, phase-in, randomisation (numpy only).

A *source* is ``random`` (`formctl.generators.random_scenario`, the paper's setting) or
``family:NAME[:SIZE]`` (`formctl.families.make_family`; SIZE defaults to the family's
`formctl.families.DEFAULT_SIZES` entry). A *mixture* is an ordered tuple of ``(source, weight)``
pairs; `parse_scenarios` reads it from the ``--scenarios`` text
(``random=0.4,family:ring=0.1,family:gap``: a missing weight is 1) or from the names ``random``
and ``mixture`` (`MIXTURE`: random plus every family at its default size).

Every source gets its own batched environment (its episodes share formations), with a share of
the ``--batch`` environments proportional to its weight (`sub_batch_sizes`); weights are shares
of *environments*, not of transitions, so a source of larger formations puts more robot
transitions in the replay buffer per step. Episode ``k`` of source ``j`` draws its scenario with
seed `source_seed` ``= 10**6 (seed + 1) + k + 10**9 j`` (source 0 keeps the single-source seeds;
all are >= 10**6, disjoint from the evaluation seeds 5000+ and the test seeds 10000+ / 20000+).

Phase-in (`phase_in_fraction`): the first source runs from the start; every other source's
environments are stepped on a fraction ``p`` of the training iterations, ``p`` rising linearly
from 0 to 1 over the first ``curriculum_fraction`` of the episodes (the goal-radius curriculum's
span), then 1.

Domain randomisation (`episode_dynamics`): per training episode, drawn from
``default_rng([3, scenario seed])``, the actuators of `formctl.rl.mismatch.Mismatch` around the
configured ones, with half-width ``r`` (``randomize_mismatch``): gains times U(1 - r, 1 + r),
turn-rate bias plus U(-r, r) rad/s, speed bias plus U(-r/4, r/4) m/s, slip bound plus
U(0, r/2); and the disturbance on with probability ``randomize_noise``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from formctl.errors import ConfigError

__all__ = [
    "MIXTURE", "DYNAMICS_FIELDS", "parse_scenarios", "normalize_scenarios", "check_source", "source_scenario",
    "source_seed", "sub_batch_sizes", "phase_in_fraction", "episode_dynamics", "describe_mixture",
]

#: Weight of ``random`` in the ``mixture`` preset; the rest is shared equally by the families.
RANDOM_SHARE = 0.4
#: Columns of a dynamics row (`episode_dynamics`, `formctl.rl.mismatch.BatchMismatchPlant`).
DYNAMICS_FIELDS = ("gain_v", "gain_omega", "bias_v", "bias_omega", "slip", "noise")


def _mixture() -> tuple[tuple[str, float], ...]:
    from formctl.families import FAMILIES

    share = (1.0 - RANDOM_SHARE) / len(FAMILIES)
    return (("random", RANDOM_SHARE), *((f"family:{name}", share) for name in FAMILIES))


#: The ``mixture`` preset: ``random`` 0.4, each of the 7 families (default sizes) 0.6 / 7.
MIXTURE: tuple[tuple[str, float], ...] = _mixture()


def check_source(source: str, what: str = "scenarios") -> str:
    """Validate one source name (``random`` or ``family:NAME[:SIZE]``) and return it.

    Parameters
    ----------
    source : str
    what : str
        The setting named in the error message.

    Raises
    ------
    ConfigError
        Naming the bad entry: an unknown source, an unknown family or a size the family refuses.
    """
    if not isinstance(source, str):
        raise ConfigError(f"{what}: entry {source!r} is not a string")
    if source == "random":
        return source
    if not source.startswith("family:"):
        raise ConfigError(f"{what}: unknown source {source!r}; expected random, family:NAME or family:NAME:SIZE")
    try:
        source_scenario(source, 0)
    except ConfigError as exc:
        raise ConfigError(f"{what}: entry {source!r}: {exc}") from None
    return source


def _weight(value: Any, source: str, what: str) -> float:
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{what}: weight of {source!r} is not a number: {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(w) or w <= 0:
        raise ConfigError(f"{what}: weight of {source!r} must be a finite number > 0, got {value!r}")
    return w


def parse_scenarios(text: str, what: str = "--scenarios") -> tuple[tuple[str, float], ...]:
    """Parse ``"random=0.4,family:ring=0.1,family:gap"`` (missing weights are 1), or ``mixture``.

    Parameters
    ----------
    text : str
        Comma-separated ``SOURCE[=WEIGHT]`` entries; ``mixture`` anywhere expands to `MIXTURE`.
    what : str
        The setting named in error messages.

    Returns
    -------
    tuple of (str, float)
        The ordered, validated mixture.
    """
    pairs: list[tuple[str, Any]] = []
    for item in str(text).split(","):
        item = item.strip()
        if not item:
            raise ConfigError(f"{what}: empty entry in {text!r}")
        source, sep, weight = item.partition("=")
        source = source.strip()
        if source == "mixture":
            if sep:
                raise ConfigError(f"{what}: 'mixture' is a preset and takes no weight")
            pairs.extend(MIXTURE)
        else:
            pairs.append((source, weight.strip() if sep else 1.0))
    return normalize_scenarios(pairs, what)


def normalize_scenarios(value: Any, what: str = "train.scenarios") -> tuple[tuple[str, float], ...]:
    """Any accepted spelling of a mixture as the canonical tuple of ``(source, weight)`` pairs.

    Parameters
    ----------
    value : str, sequence or mapping
        A `parse_scenarios` string; a sequence of source names (weight 1 each) and/or
        ``(source, weight)`` pairs; or a ``{source: weight}`` mapping.
    what : str
        The setting named in error messages.

    Raises
    ------
    ConfigError
        For an empty mixture, a repeated source, a bad source or a weight that is not > 0.
    """
    if isinstance(value, str):
        return parse_scenarios(value, what)
    items = list(value.items()) if isinstance(value, dict) else list(value)
    if not items:
        raise ConfigError(f"{what}: give at least one source")
    out: list[tuple[str, float]] = []
    for item in items:
        if isinstance(item, str):
            if item == "mixture":
                out.extend(MIXTURE)
                continue
            source, weight = item, 1.0
        elif isinstance(item, Sequence) and len(item) == 2:
            source, weight = item
        else:
            raise ConfigError(f"{what}: entry {item!r} is neither a source nor a (source, weight) pair")
        out.append((check_source(source, what), _weight(weight, source, what)))
    seen: set[str] = set()
    for source, _ in out:
        if source in seen:
            raise ConfigError(f"{what}: source {source!r} appears twice")
        seen.add(source)
    return tuple(out)


def describe_mixture(scenarios: Sequence[tuple[str, float]]) -> str:
    """The ``--scenarios`` text of a mixture (``random=0.4,family:ring=0.0857...``)."""
    return ",".join(f"{s}={w:g}" for s, w in scenarios)


def source_scenario(source: str, seed: int) -> Any:
    """The scenario (`formctl.scenario.ScenarioConfig`) of ``source`` for ``seed``.

    Parameters
    ----------
    source : str
        ``random`` or ``family:NAME[:SIZE]``.
    seed : int
    """
    if source == "random":
        from formctl.generators import random_scenario

        return random_scenario(int(seed))
    from formctl.families import family_configs

    return family_configs(source, 1, int(seed))[0]


def source_seed(seed: int, source_index: int, k: int) -> int:
    """Scenario seed of episode ``k`` of source ``source_index`` in run ``seed``: ``10**6 (seed + 1) + k + 10**9 j``.

    Parameters
    ----------
    seed : int
        The run's seed.
    source_index : int
        Position ``j`` of the source in the mixture (0 keeps the single-source seeds).
    k : int
        The source's episode counter.
    """
    return 10**6 * (int(seed) + 1) + int(k) + 10**9 * int(source_index)


def sub_batch_sizes(weights: Sequence[float], total: int) -> list[int]:
    """Environments per source: ``total`` split in proportion to ``weights``, at least 1 each.

    Largest remainders (ties to the earlier source) of the quotas ``total w_j / sum(w)``; a source
    left with none then takes one from the largest sub-batch.

    Parameters
    ----------
    weights : sequence of float
        Relative weights, > 0.
    total : int
        Environments in all (``--batch``), at least ``len(weights)``.
    """
    m = len(weights)
    if total < m:
        raise ConfigError(f"--batch: {total} environments cannot hold {m} scenario sources (need >= {m})")
    quota = np.asarray(weights, float) / float(np.sum(weights)) * total
    sizes = [int(q) for q in np.floor(quota)]
    order = sorted(range(m), key=lambda i: (-(quota[i] - sizes[i]), i))
    for i in order[: total - sum(sizes)]:
        sizes[i] += 1
    for i in range(m):
        if sizes[i] == 0:
            sizes[int(np.argmax(sizes))] -= 1
            sizes[i] = 1
    return sizes


def phase_in_fraction(episodes_done: int, span: float) -> float:
    """Fraction ``p`` of iterations on which a phased-in source is stepped: ``min(1, episodes_done / span)``.

    Parameters
    ----------
    episodes_done : int
        Finished training episodes so far.
    span : float
        Episodes over which ``p`` rises from 0 to 1 (``curriculum_fraction * episodes``); 0 means 1 at once.
    """
    return 1.0 if span <= 0 else min(1.0, float(episodes_done) / span)


def episode_dynamics(mismatch: dict[str, float], noise: bool, randomize_mismatch: float, randomize_noise: float,
                     scenario_seed: int) -> np.ndarray:
    """The dynamics row ``(6,)`` (`DYNAMICS_FIELDS`) of one training episode.

    Parameters
    ----------
    mismatch : dict
        The configured `formctl.rl.mismatch.Mismatch` keywords (the centre of the draw).
    noise : bool
        The configured disturbance (on in every episode when True).
    randomize_mismatch : float
        Half-width ``r`` in [0, 1): gains times U(1 - r, 1 + r), turn-rate bias + U(-r, r) rad/s,
        speed bias + U(-r/4, r/4) m/s, slip bound + U(0, r/2) (kept below 0.95).
    randomize_noise : float
        Probability in [0, 1] that the episode has the disturbance.
    scenario_seed : int
        The episode's scenario seed; the draw uses ``default_rng([3, scenario_seed])``.
    """
    from formctl.rl.mismatch import Mismatch

    m = Mismatch(**mismatch)
    r = float(randomize_mismatch)
    u = np.random.default_rng([3, int(scenario_seed)]).random(6)  # always six draws: streams do not depend on r, p
    row = np.array([m.gain_v, m.gain_omega, m.bias_v, m.bias_omega, m.slip, float(noise)])
    if r > 0:
        row[0] *= 1.0 - r + 2.0 * r * u[0]
        row[1] *= 1.0 - r + 2.0 * r * u[1]
        row[2] += 0.25 * r * (2.0 * u[2] - 1.0)
        row[3] += r * (2.0 * u[3] - 1.0)
        row[4] = min(0.95, row[4] + 0.5 * r * u[4])
    if randomize_noise > 0 and not noise:
        row[5] = float(u[5] < randomize_noise)
    return row
