"""The residual gate of Eq. (9) and its composition stage."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formctl.errors import ConfigError
from formctl.generators import paper_scenario
from formctl.pipeline import Gate
from formctl.safety.gate import ConstantGate, ResidualGate, compose_residual
from formctl.scenario import FormationSpec, ObstacleSpec, ScenarioConfig
from formctl.world import build_world


def _one_robot_world(robot_xy, goal_xy, obstacle=None):
    cfg = ScenarioConfig(
        formations=(FormationSpec(start=robot_xy, goal=goal_xy, offsets=((0.0, 0.0),)),),
        obstacles=() if obstacle is None else (ObstacleSpec(center=obstacle[:2], radius=obstacle[2]),),
    )
    return build_world(cfg)


def test_min_rule_closed_form():
    # clearance = 4 - 1 - 0.3 = 2.7 m, goal distance 1.0 m: lambda = 1.0 / 2.5 = 0.4
    w = _one_robot_world((0.0, 0.0), (1.0, 0.0), obstacle=(0.0, 4.0, 1.0))
    assert ResidualGate().gate(w.start, w)[0, 0] == pytest.approx(0.4)
    # goal far, clearance 0.5 m: lambda = 0.2 (= the floor exactly)
    w = _one_robot_world((0.0, 0.0), (8.0, 0.0), obstacle=(0.0, 1.8, 1.0))
    assert ResidualGate().gate(w.start, w)[0, 0] == pytest.approx(0.2)
    # clearance 1.5 m, goal 8 m, scale 2.5: 0.6
    w = _one_robot_world((0.0, 0.0), (8.0, 0.0), obstacle=(0.0, 2.8, 1.0))
    assert ResidualGate().gate(w.start, w)[0, 0] == pytest.approx(0.6)
    assert ResidualGate(scale=1.0).gate(w.start, w)[0, 0] == pytest.approx(1.0)  # saturates at 1
    assert ResidualGate(lambda_min=0.7).gate(w.start, w)[0, 0] == pytest.approx(0.7)


def test_at_the_goal_and_inside_a_margin_the_floor_holds():
    w = _one_robot_world((0.0, 0.0), (0.0, 0.0), obstacle=(5.0, 5.0, 1.0))
    assert ResidualGate().gate(w.start, w)[0, 0] == pytest.approx(0.2)
    poses = w.start.copy()
    poses[0, 0, :2] = [5.0, 3.9]  # 0.1 m from the obstacle edge: negative clearance
    assert ResidualGate().gate(poses, w)[0, 0] == pytest.approx(0.2)


def test_without_obstacles_only_the_goal_distance_counts():
    w = _one_robot_world((0.0, 0.0), (1.25, 0.0))
    assert ResidualGate().gate(w.start, w)[0, 0] == pytest.approx(0.5)


@given(st.integers(0, 10_000), st.floats(0.1, 10.0), st.floats(0.0, 1.0))
def test_gate_is_bounded_and_monotone_in_scale(seed, scale, lam_min):
    w = build_world([paper_scenario()])
    rng = np.random.default_rng(seed)
    poses = w.start.copy()
    poses[..., :2] += rng.uniform(-6, 6, (1, 1, 2)) + rng.normal(0, 0.5, poses.shape[:2] + (2,))
    lam = ResidualGate(scale, lam_min).gate(poses, w)
    assert lam.shape == (1, w.n_robots)
    assert np.all((lam >= lam_min - 1e-12) & (lam <= 1.0 + 1e-12))
    assert np.all(ResidualGate(scale * 2, lam_min).gate(poses, w) <= lam + 1e-12)


def test_robots_of_one_formation_share_the_goal_term():
    from dataclasses import replace

    from formctl.kabsch import centroids

    w = build_world(replace(paper_scenario(), obstacles=()))
    lam = ResidualGate(scale=30.0, lambda_min=0.0).gate(w.start, w)
    gd = np.linalg.norm(centroids(w.start, w.formations) - w.goals, axis=-1)  # (1, M)
    np.testing.assert_allclose(lam, np.clip(gd / 30.0, 0, 1)[:, w.group])


def test_compose_and_constant_gate():
    w = build_world([paper_scenario()])
    rng = np.random.default_rng(0)
    ug, ur = rng.normal(size=(2, 1, w.n_robots, 2))
    lam = ResidualGate().gate(w.start, w)
    np.testing.assert_allclose(compose_residual(ug, ur, lam), ug + lam[..., None] * ur)
    one = ConstantGate(1.0).gate(w.start, w)
    np.testing.assert_array_equal(compose_residual(ug, ur, one), ug + ur)
    assert isinstance(ResidualGate(), Gate) and isinstance(ConstantGate(), Gate)


def test_bad_gate_parameters_are_refused():
    with pytest.raises(ConfigError, match="scale"):
        ResidualGate(scale=0.0)
    with pytest.raises(ConfigError, match="lambda_min"):
        ResidualGate(lambda_min=1.5)


@given(st.integers(0, 10_000), st.floats(0.0, 4.0), st.integers(0, 4), st.floats(0.5, 4.0), st.floats(0.0, 1.0))
def test_compiled_gate_equals_the_numpy_reference_bit_for_bit(seed, spread, n_obst, scale, lambda_min):
    from formctl.generators import random_scenario
    from formctl.world import build_world

    world = build_world(random_scenario(seed, n_obstacles=n_obst))
    poses = world.start + np.random.default_rng(seed).normal(0.0, spread, world.start.shape)
    g = ResidualGate(scale, lambda_min)
    np.testing.assert_array_equal(g.gate(poses, world), g.gate_reference(poses, world))
