"""The paper's potential-field guidance law."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st


@given(st.integers(0, 10_000), st.floats(0.0, 3.0))
def test_fused_field_equals_its_numpy_composition_bit_for_bit(seed, spread):
    """`field_velocity` = attraction + obstacle repulsion + separation, as the numpy expression computes them."""
    from formctl._kernels import field_velocity, obstacle_repulsion, separation_velocity
    from formctl.generators import random_scenario
    from formctl.guidance.potential_field import PotentialFieldGains
    from formctl.kabsch import centroids
    from formctl.world import build_world

    g = PotentialFieldGains()
    world = build_world(random_scenario(seed))
    poses = world.start + np.random.default_rng(seed).normal(0.0, spread, world.start.shape)
    fs = world.formations
    c = centroids(poses, fs)
    to_goal = world.goals - c
    dist = np.sqrt((to_goal**2).sum(-1))[..., None]
    v = (to_goal * (g.cruise_speed * np.minimum(1.0 / np.maximum(dist, 1e-9), 1.0 / g.slow_radius)))[:, fs.group]
    x, y = poses[..., 0], poses[..., 1]
    ox, oy = obstacle_repulsion(x, y, world.obstacles, world.d_safe, g.k_obstacle, g.obstacle_influence)
    sx, sy = separation_velocity(x, y, g.k_separation, g.separation_distance)
    vx, vy = field_velocity(x, y, fs.group, c, world.goals, g.cruise_speed, g.slow_radius, world.obstacles,
                            world.d_safe, g.k_obstacle, g.obstacle_influence, g.k_separation, g.separation_distance)
    np.testing.assert_array_equal(vx, v[..., 0] + ox + sx)
    np.testing.assert_array_equal(vy, v[..., 1] + oy + sy)
