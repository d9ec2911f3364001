import math
import textwrap

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formctl.errors import ConfigError
from formctl.formations import min_pairwise_distance, template, validate_template
from formctl.generators import paper_scenario, random_scenario
from formctl.metrics import obstacle_distances
from formctl.scenario import load_scenario, scenario_to_toml
from formctl.world import build_world

BASE = """
[scenario]
name = "t"
[[formations]]
shape = "triangle"
start = [-6.0, -6.0]
goal = [6.0, 6.0]
[[formations]]
shape = "square"
start = [-6.0, 6.0]
goal = [6.0, -6.0]
[[obstacles]]
center = [0.0, 0.0]
radius = 1.0
"""


def _write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(textwrap.dedent(text))
    return p


def test_templates_sizes():
    tri = template("triangle")
    assert min_pairwise_distance(tri) == pytest.approx(1.2)
    sq = template("square")
    assert min_pairwise_distance(sq) == pytest.approx(1.2)
    x = template("x")
    np.testing.assert_allclose(x[0], [0, 0])
    assert min_pairwise_distance(x) == pytest.approx(0.8 * math.sqrt(2))
    for t in (tri, sq, x, template([[0, 0], [1, 0], [5, 3]], 2.0)):
        np.testing.assert_allclose(t.mean(0), 0.0, atol=1e-12)


def test_template_too_tight_refused():
    with pytest.raises(ConfigError, match="slots 0 and 1 .* closer than d_min"):
        validate_template(template([[0, 0], [0.2, 0], [1, 1]]), 0.3, "formations[0]")


def test_load_valid_and_defaults(tmp_path):
    cfg = load_scenario(_write(tmp_path, BASE))
    assert cfg.robots.v_max == 1.4 and cfg.safety.d_min == 0.3 and cfg.scenario.horizon == 640
    w = build_world(cfg)
    assert w.start.shape == (1, 7, 3) and w.goals.shape == (1, 2, 2) and w.obstacles.shape == (1, 1, 3)
    # heading omitted: points from start to goal
    np.testing.assert_allclose(w.start[0, :3, 2], math.atan2(12, 12))
    np.testing.assert_allclose(w.start[0, 3:, 2], math.atan2(-12, 12))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace('name = "t"', 'name = "t"\nspeed = 3'), r"scenario\.speed: unknown key"),
        (lambda s: s + "\n[extra]\n", "unknown top-level key 'extra'"),
        (lambda s: s.replace("goal = [6.0, 6.0]", "goal = [16.0, 6.0]"), r"formations\[0\]\.goal: .* outside the workspace"),
        (lambda s: s.replace("start = [-6.0, -6.0]", "start = [-1.0, -0.5]"), r"formations\[0\]\.start: robot .* obstacles\[0\]"),
        (lambda s: s.replace("start = [-6.0, 6.0]", "start = [-6.0, -4.5]"), r"formations\[1\]\.start: .* d_group"),
        (lambda s: s.replace('shape = "triangle"', "offsets = [[0.0, 0.0], [0.1, 0.0]]"), r"formations\[0\].*closer than d_min"),
        (lambda s: s.replace('shape = "triangle"', 'shape = "hexagon"'), r"formations\[0\]\.shape: unknown shape"),
        (lambda s: s.replace('name = "t"', 'name = "t"\ndt = -0.1'), r"scenario\.dt: must be > 0"),
        (lambda s: s.replace('name = "t"', 'name = "t"\nhorizon = 1.5'), r"scenario\.horizon: expected a positive integer"),
        (lambda s: s.replace("radius = 1.0", 'radius = "big"'), r"obstacles\[0\]\.radius: expected a finite number"),
        (lambda s: s.replace("goal = [6.0, -6.0]", "goal = [6.0, 5.0]"), r"formations\[1\]\.goal: .* d_group"),
        (lambda s: s.replace("goal = [6.0, 6.0]", "goal = [6.0]"), r"formations\[0\]\.goal: expected a list of 2"),
        (lambda s: s.replace('shape = "triangle"\n', ""), r"formations\[0\]: give exactly one of 'shape' or 'offsets'"),
        (lambda s: s.replace("[robots]", "") + "\n[robots]\nv_max = nan\n", r"robots\.v_max"),
    ],
)
def test_bad_input_names_field(tmp_path, edit, message):
    with pytest.raises(ConfigError, match=message):
        load_scenario(_write(tmp_path, edit(BASE)))


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_scenario(_write(tmp_path, "[scenario\n"))
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "nope.toml")


def test_toml_round_trip(tmp_path):
    for cfg in (paper_scenario(), random_scenario(7)):
        p = tmp_path / "rt.toml"
        p.write_text(scenario_to_toml(cfg))
        back = load_scenario(p)
        assert back == cfg


def test_paper_preset_matches_table_one():
    cfg = paper_scenario()
    w = build_world(cfg)
    assert w.n_robots == 12 and list(w.formations.counts) == [3, 4, 5]
    assert (w.dt, w.horizon, w.v_max, w.omega_max) == (0.2, 640, 1.4, 2.2)
    assert w.obstacles.shape == (1, 3, 3)
    assert tuple(w.workspace) == (-10, 10, -10, 10)


@given(st.integers(0, 10_000))
def test_random_scenarios_valid_and_seeded(seed):
    a, b = random_scenario(seed), random_scenario(seed)
    assert a == b
    w = build_world(a)
    d = obstacle_distances(w.start, w.obstacles) - w.obstacles[:, None, :, 2]
    assert d.min() >= w.d_safe
    goals = w.goals[0]
    assert min(np.linalg.norm(goals[i] - goals[j]) for i in range(3) for j in range(i + 1, 3)) >= w.d_group
    lo, hi = w.workspace[[0, 2]], w.workspace[[1, 3]]
    assert np.all(w.start[0, :, :2] > lo) and np.all(w.start[0, :, :2] < hi)


def test_build_world_refuses_mixed_batches():
    a = paper_scenario()
    b = random_scenario(1, shapes=("triangle", "square"))
    with pytest.raises(ConfigError, match="formations differ"):
        build_world([a, b])
