"""The 18-value local observation: layout on a closed-form case, invariances, bounds, no torch."""

import subprocess
import sys

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from formctl.generators import paper_scenario, random_scenario
from formctl.rl.observations import FAR, FIELDS, OBS_DIM, local_observations, observation_bounds
from formctl.scenario import ObstacleSpec
from formctl.world import build_world


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def test_layout_closed_form():
    world = build_world(paper_scenario())
    poses = world.start.copy()
    poses[0, 0] = [1.0, 2.0, np.pi / 2]  # robot 0 (triangle) faces +y
    obs = local_observations(poses, world)
    assert obs.shape == (1, 12, OBS_DIM) and obs.dtype == np.float32
    o = obs[0, 0]
    np.testing.assert_allclose(o[FIELDS["pose"]], [1.0, 2.0, np.pi / 2], rtol=1e-6)
    # Teammates 1 and 2, world offsets rotated by -90 deg into the body frame: (dx, dy) -> (dy, -dx).
    rel = poses[0, 1:3, :2] - [1.0, 2.0]
    order = np.argsort(np.linalg.norm(rel, axis=1))
    expect = np.stack([rel[:, 1], -rel[:, 0]], axis=1)[order].ravel()
    np.testing.assert_allclose(o[FIELDS["teammates"]], expect, rtol=1e-5, atol=1e-5)
    c = poses[0, :3, :2].mean(0)
    g = world.goals[0, 0] - c
    np.testing.assert_allclose(o[FIELDS["goal"]], [g[1], -g[0]], rtol=1e-5, atol=1e-5)
    obst = o[FIELDS["obstacles"]].reshape(3, 3)
    centres = world.obstacles[0, :, :2] - [1.0, 2.0]
    clearance = np.linalg.norm(centres, axis=1) - world.obstacles[0, :, 2]
    k = np.argsort(clearance)
    np.testing.assert_allclose(obst[:, 2], world.obstacles[0, k, 2], rtol=1e-6)
    np.testing.assert_allclose(obst[:, :2], np.stack([centres[k, 1], -centres[k, 0]], 1), rtol=1e-5, atol=1e-5)


def test_missing_obstacles_are_padded_far_away():
    cfg = paper_scenario()
    from dataclasses import replace

    world = build_world(replace(cfg, obstacles=(ObstacleSpec((0.0, 0.0), 1.0),)))
    o = local_observations(world.start, world)[0, :, FIELDS["obstacles"]].reshape(12, 3, 3)
    np.testing.assert_array_equal(o[:, 1:, 0], FAR)
    np.testing.assert_array_equal(o[:, 1:, 1:], 0.0)
    np.testing.assert_allclose(o[:, 0, 2], 1.0)


@given(seed=st.integers(0, 10_000), angle=st.floats(-np.pi, np.pi), shift=st.tuples(st.floats(-3, 3), st.floats(-3, 3)))
def test_relative_fields_invariant_to_rigid_motion_of_the_scene(seed, angle, shift):
    world = build_world(random_scenario(seed))
    r = _rot(angle)
    t = np.asarray(shift)
    poses = world.start
    moved = poses.copy()
    moved[..., :2] = poses[..., :2] @ r.T + t
    moved[..., 2] = np.pi - np.mod(np.pi - (poses[..., 2] + angle), 2 * np.pi)
    from dataclasses import replace

    w2 = replace(
        world,
        goals=world.goals @ r.T + t,
        obstacles=np.concatenate([world.obstacles[..., :2] @ r.T + t, world.obstacles[..., 2:]], -1),
    )
    a, b = local_observations(poses, world), local_observations(moved, w2)
    np.testing.assert_allclose(a[..., FIELDS["goal"].start :], b[..., FIELDS["goal"].start :], atol=2e-4)

    # Equidistant teammates (square and X corners) may swap under rounding: compare their distances.
    da = np.linalg.norm(a[..., FIELDS["teammates"]].reshape(*a.shape[:2], 2, 2), axis=-1)
    db = np.linalg.norm(b[..., FIELDS["teammates"]].reshape(*b.shape[:2], 2, 2), axis=-1)
    np.testing.assert_allclose(da, db, atol=2e-4)


@given(seed=st.integers(0, 10_000), noise=st.floats(0, 30))
def test_observations_lie_in_their_bounds(seed, noise):
    world = build_world(random_scenario(seed))
    rng = np.random.default_rng(seed)
    poses = world.start.copy()
    poses[..., :2] += rng.normal(0, noise, poses[..., :2].shape)
    obs = local_observations(poses, world)
    lo, hi = observation_bounds(world.workspace)
    assert obs.dtype == np.float32 and lo.dtype == np.float32
    assert np.all(obs >= lo) and np.all(obs <= hi)


def test_observations_are_batched_per_environment():
    worlds = [build_world(random_scenario(s)) for s in (1, 2)]
    both = build_world([random_scenario(1), random_scenario(2)])
    together = local_observations(both.start, both)
    for i, w in enumerate(worlds):
        np.testing.assert_array_equal(together[i], local_observations(w.start, w)[0])


def test_observation_module_runs_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['gymnasium'] = None\n"
        "from formctl.rl.observations import local_observations\n"
        "from formctl.rl.mismatch import MismatchPlant\n"
        "from formctl.generators import paper_scenario\n"
        "from formctl.world import build_world\n"
        "w = build_world(paper_scenario()); print(local_observations(w.start, w).shape)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "(1, 12, 18)" in proc.stdout


@given(st.integers(0, 10_000), st.floats(0.0, 4.0), st.integers(0, 5))
def test_compiled_observation_equals_the_numpy_reference_bit_for_bit(seed, spread, n_obst):
    from formctl.generators import random_scenario
    from formctl.rl.observations import local_observations_reference
    from formctl.world import build_world

    world = build_world(random_scenario(seed, n_obstacles=n_obst))
    rng = np.random.default_rng(seed)
    poses = world.start + rng.normal(0.0, spread, world.start.shape)
    poses[..., 2] = rng.uniform(-np.pi, np.pi, poses.shape[:-1])
    np.testing.assert_array_equal(local_observations(poses, world), local_observations_reference(poses, world))
