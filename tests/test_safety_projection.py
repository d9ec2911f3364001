"""The safe Kabsch state projection and the formation-keeping control term."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formctl.builder import PipelineSpec, build_pipeline
from formctl.errors import ConfigError
from formctl.generators import paper_scenario, random_scenario
from formctl.kabsch import KabschProjection, centroids, formation_error, kabsch_align
from formctl.pipeline import ControlTerm, Projection
from formctl.safety.barriers import BarrierParams, barrier_values
from formctl.safety.projection import KabschControlTerm, SafeKabschProjection, make_control_projection
from formctl.world import build_world

PARAMS = BarrierParams()
WORLD = build_world([paper_scenario(), random_scenario(5), random_scenario(9)])


def _perturbed(seed: int, spread: float):
    rng = np.random.default_rng(seed)
    poses = WORLD.start.copy()
    poses[..., :2] += rng.normal(0.0, spread, poses.shape[:2] + (2,))
    poses[..., 2] = rng.uniform(-np.pi, np.pi, poses.shape[:2])
    return poses


@given(st.integers(0, 100_000), st.floats(0.05, 1.5), st.floats(0.0, 1.0))
def test_projection_never_lowers_a_barrier_below_zero(seed, spread, alpha):
    """Any poses, safe or not: after the projection each barrier is >= min(before, 0)."""
    poses = _perturbed(seed, spread)
    before = barrier_values(poses, WORLD, PARAMS)
    out = SafeKabschProjection(alpha).project(poses, WORLD)
    after = barrier_values(out, WORLD, PARAMS)
    for key in before:
        assert np.all(after[key] >= np.minimum(before[key], 0.0) - 1e-9), key
    np.testing.assert_array_equal(out[..., 2], poses[..., 2])


@given(st.integers(0, 100_000), st.floats(0.0, 1.0))
def test_projection_contracts_formation_error_at_most_like_the_paper(seed, alpha):
    poses = _perturbed(seed, 0.1)
    proj = SafeKabschProjection(alpha)
    beta = proj.fractions(poses, WORLD)
    assert np.all((beta >= 0) & (beta <= 1))
    e0 = formation_error(poses, WORLD.formations)
    e1 = formation_error(proj.project(poses, WORLD), WORLD.formations)
    assert np.all(e1 <= e0 + 1e-12)
    assert np.all(e1 >= (1 - alpha) * e0 - 1e-12)


def test_equals_the_paper_projection_away_from_every_barrier():
    world = build_world([paper_scenario()])
    poses = world.start.copy()
    poses[..., :2] += np.random.default_rng(0).normal(0, 0.02, poses.shape[:2] + (2,))
    np.testing.assert_allclose(SafeKabschProjection(0.8).project(poses, world),
                               KabschProjection(0.8).project(poses, world), atol=1e-12)


def test_robot_whose_slot_lies_in_an_obstacle_is_held_at_the_margin():
    """The paper's projection pushes the robot into the obstacle; the safe one stops it on the margin."""
    world = build_world([paper_scenario()])
    poses = world.start.copy()
    ox, oy, r = world.obstacles[0, 0]
    margin = r + world.d_safe + PARAMS.buffer
    m = world.group == 1  # the square: put its centroid so that robot 4's slot is inside obstacle 0
    slots = kabsch_align(poses, world.formations).slots
    shift = np.array([ox + margin - 0.1, oy]) - slots[0, 4]
    poses[0, m, :2] += shift
    poses[0, 4, :2] = [ox + margin + 0.05, oy]  # robot 4 itself still outside
    plain = KabschProjection(0.8).project(poses, world)
    safe = SafeKabschProjection(0.8).project(poses, world)
    assert np.linalg.norm(plain[0, 4, :2] - [ox, oy]) < margin
    assert np.linalg.norm(safe[0, 4, :2] - [ox, oy]) >= margin - 1e-12
    beta = SafeKabschProjection(0.8).fractions(poses, world)
    assert 0.0 < beta[0, 4] < 1.0  # shortened, not frozen
    assert np.all(beta[0, world.group == 0] == 1.0)  # the far-away triangle is untouched


def test_formation_pushed_toward_another_keeps_its_centroid():
    """A shortened step that would move a centroid into another formation's margin becomes uniform."""
    world = build_world([paper_scenario()])
    poses = world.start.copy()
    fs = world.formations
    # bring the triangle's centroid exactly to the group margin of the square and distort it
    c = centroids(poses, fs)[0]
    d = world.d_group + PARAMS.buffer
    direction = (c[0] - c[1]) / np.linalg.norm(c[0] - c[1])
    tri = fs.group == 0
    poses[0, tri, :2] += c[1] + direction * (d + 1e-4) - c[0]
    poses[0, np.flatnonzero(tri)[0], :2] += [0.3, -0.2]
    before = barrier_values(poses, world, PARAMS)["group"]
    out = SafeKabschProjection(0.8).project(poses, world)
    after = barrier_values(out, world, PARAMS)["group"]
    assert np.all(after >= np.minimum(before, 0) - 1e-12)


def test_projection_modes_through_the_builder():
    p = build_pipeline(PipelineSpec(projection="safe-state", alpha=0.5))
    assert isinstance(p.projection, SafeKabschProjection) and p.projection.alpha == 0.5 and p.alpha == 0.5
    assert isinstance(p.projection, Projection)
    c = build_pipeline(PipelineSpec(projection="control", alpha=0.6))
    assert c.projection is None and c.alpha == 0.0
    (term,) = c.control_terms
    assert isinstance(term, ControlTerm) and term.alpha == 0.6


def test_bad_parameters_are_refused():
    with pytest.raises(ConfigError, match="alpha"):
        SafeKabschProjection(1.5)
    with pytest.raises(ConfigError, match="alpha"):
        make_control_projection(-0.1)
    with pytest.raises(ConfigError, match="lookahead"):
        make_control_projection(0.8, lookahead=0.0)


def test_control_term_closed_form():
    world = build_world([paper_scenario()])
    poses = world.start.copy()
    u = np.full((1, world.n_robots, 2), 0.3)
    term = KabschControlTerm(alpha=0.8, lookahead=0.25)
    np.testing.assert_allclose(term.apply(poses, u, world), u, atol=1e-12)  # on its slots: untouched
    # move robot 0 forward along its heading by 0.1 m (rest of the triangle fixed)
    th = poses[0, 0, 2]
    moved = poses.copy()
    moved[0, 0, :2] += 0.1 * np.array([np.cos(th), np.sin(th)])
    slots = kabsch_align(moved, world.formations).slots
    d = slots[0, 0] - moved[0, 0, :2]
    along = d @ [np.cos(th), np.sin(th)]
    cross = d @ [-np.sin(th), np.cos(th)]
    out = term.apply(moved, u, world)
    assert out[0, 0, 0] == pytest.approx(0.3 + 0.8 / world.dt * along)
    assert out[0, 0, 1] == pytest.approx(0.3 + 0.8 / world.dt * cross / 0.25)
    assert along < 0  # it is ahead of its slot, so it slows down


def test_control_projection_moves_no_state_and_stays_safe():
    from formctl.simulator import simulate

    world = build_world([paper_scenario()])
    pipe = build_pipeline(PipelineSpec(filter="central", projection="control"))
    roll = simulate(world, pipe, horizon=100)
    from formctl.dynamics import unicycle_step

    np.testing.assert_allclose(roll.poses[0, 1:], unicycle_step(roll.poses[0, :-1], roll.controls[0], world.dt),
                               atol=1e-12)
    assert roll.collisions.sum() == 0 and roll.safety_violations.sum() == 0


def test_two_formations_shortening_their_steps_toward_each_other_keep_the_centroid_margin():
    # Regression (ring family, seed 20014, step 108): two formations near each other both took
    # non-uniform steps, each within the margin against the other's unmoved centroid, and together
    # broke it (2.498 m < d_group). Each may now spend only half the margin.
    from formctl.evaluation import scenario_configs
    from formctl.simulator import simulate

    world = build_world(scenario_configs("family:ring", 1, 20014))
    pipe = build_pipeline(PipelineSpec(filter="central", projection="safe-state"))
    roll = simulate(world, pipe, horizon=130)
    c = centroids(roll.poses[0], world.formations)  # (T + 1, M, 2)
    d = np.linalg.norm(c[:, :, None] - c[:, None], axis=-1) + np.eye(c.shape[1]) * 1e3
    assert d.min(axis=(1, 2))[100:].min() < world.d_group + 0.1  # the close encounter happens ...
    assert d.min() >= world.d_group  # ... and keeps the separation
    assert roll.safety_violations[0] == 0 and roll.collisions[0] == 0
