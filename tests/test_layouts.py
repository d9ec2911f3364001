"""Generalisation layout families: valid, seeded, batchable, and what each promises geometrically."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formctl.errors import ConfigError
from formctl.evaluation import scenario_configs
from formctl.families import FAMILIES, make_family
from formctl.layouts import LAYOUTS, gap, half_width, near_wall, swap
from formctl.scenario import validate_scenario
from formctl.world import build_world


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(sorted(LAYOUTS)), st.integers(2, 8), st.integers(0, 10_000))
def test_layouts_are_valid_seeded_and_batchable(name, k, seed):
    a = make_family(name, seed, k)
    assert a == make_family(name, seed, k) and a != make_family(name, seed + 1, k)
    validate_scenario(a)
    assert len(a.formations) == k
    sizes = [len(f.template()) for f in a.formations]
    assert all(3 <= n <= 8 for n in sizes)
    world = build_world([make_family(name, s, k) for s in (seed, seed + 1, seed + 2)])  # one structure per size
    assert world.batch == 3 and world.n_robots == sum(sizes)


def test_families_cover_custom_templates():
    cfg = make_family("clutter", 0, 6)
    assert sum(f.offsets is not None for f in cfg.formations) == 3 and sum(f.shape is not None for f in cfg.formations) == 3


@pytest.mark.parametrize("seed", range(10))
def test_gap_opening_is_barely_wider_than_a_formation(seed):
    cfg = gap(seed, 3)
    (a, b) = cfg.obstacles
    opening = abs(a.center[1] - b.center[1]) - a.radius - b.radius
    widest = max(float(np.linalg.norm(f.template(), axis=1).max()) for f in cfg.formations)
    assert 2 * (widest + cfg.safety.d_safe) + 0.2 < opening < 2 * (widest + cfg.safety.d_safe) + 1.5


@pytest.mark.parametrize("seed", range(10))
def test_near_wall_goals_are_close_to_a_wall(seed):
    cfg = near_wall(seed, 4)
    h = half_width(4)
    for f in cfg.formations:
        rho = float(np.linalg.norm(f.template(), axis=1).max())
        assert min(h - abs(f.goal[0]), h - abs(f.goal[1])) < 2.6 + rho


def test_swap_pairs_exchange_ends():
    cfg = swap(3, 4)
    for p in range(2):
        a, b = cfg.formations[2 * p], cfg.formations[2 * p + 1]
        assert np.hypot(a.goal[0] - b.start[0], a.goal[1] - b.start[1]) < 0.5
        assert np.hypot(b.goal[0] - a.start[0], b.goal[1] - a.start[1]) < 1.0


def test_family_scenario_source():
    cfgs = scenario_configs("family:corridor:4", 3, 100)
    assert [c.scenario.name for c in cfgs] == ["corridor-4-100", "corridor-4-101", "corridor-4-102"]
    assert scenario_configs("family:swap", 1, 5)[0] == make_family("swap", 5)
    for bad, field in (("family:spiral", "spiral"), ("family:gap:x", "size"), ("family:gap:9", "2..8"),
                       ("family:", "unknown")):
        with pytest.raises(ConfigError, match=field):
            scenario_configs(bad, 1, 0)
    assert set(LAYOUTS) <= set(FAMILIES)
