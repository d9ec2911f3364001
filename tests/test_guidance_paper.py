"""The paper's potential-field guidance law."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 3.0), st.integers(1, 10))
def test_fused_field_equals_its_numpy_expression_bit_for_bit(seed, spread, n_formations):
    """`field_velocity` = attraction + obstacle repulsion + separation + formation repulsion, as numpy computes them.

    Up to 7 formations the compiled loop sums the formation terms in numpy's order; from 8 on numpy
    sums pairwise and the expression stays in numpy: both sides of that switch are covered.
    """
    from formctl._kernels import field_velocity, obstacle_repulsion, separation_velocity
    from formctl.generators import random_scenario
    from formctl.guidance.potential_field import PotentialFieldGains
    from formctl.kabsch import centroids
    from formctl.scenario import ScenarioConfig, ScenarioSection
    from formctl.world import build_world

    g = PotentialFieldGains()
    base = ScenarioConfig(scenario=ScenarioSection(workspace=(-30.0, 30.0, -30.0, 30.0)))
    world = build_world(random_scenario(seed, shapes=["triangle"] * n_formations, base=base, min_travel=4.0))
    poses = world.start + np.random.default_rng(seed).normal(0.0, spread, world.start.shape)
    fs = world.formations
    c = centroids(poses, fs)
    to_goal = world.goals - c
    dist = np.sqrt((to_goal**2).sum(-1))[..., None]
    v = (to_goal * (g.cruise_speed * np.minimum(1.0 / np.maximum(dist, 1e-9), 1.0 / g.slow_radius)))[:, fs.group]
    x, y = poses[..., 0], poses[..., 1]
    ox, oy = obstacle_repulsion(x, y, world.obstacles, world.d_safe, g.k_obstacle, g.obstacle_influence)
    sx, sy = separation_velocity(x, y, g.k_separation, g.separation_distance)
    ref_x, ref_y = v[..., 0] + ox + sx, v[..., 1] + oy + sy
    reach = world.d_group + g.group_influence
    if fs.n_formations > 1:
        cx = c[..., 0][:, :, None] - c[..., 0][:, None, :]
        cy = c[..., 1][:, :, None] - c[..., 1][:, None, :]
        dd = np.sqrt(cx * cx + cy * cy)
        mag = g.k_group * np.maximum(reach - dd, 0.0) / np.maximum(dd, 1e-9)
        m = fs.n_formations
        mag[:, np.arange(m), np.arange(m)] = 0.0
        ref_x = ref_x + (mag * cx).sum(-1)[:, fs.group]
        ref_y = ref_y + (mag * cy).sum(-1)[:, fs.group]
    vx, vy = field_velocity(x, y, fs.group, c, world.goals, g.cruise_speed, g.slow_radius, world.obstacles,
                            world.d_safe, g.k_obstacle, g.obstacle_influence, g.k_separation, g.separation_distance,
                            g.k_group, reach)
    np.testing.assert_array_equal(vx, ref_x)
    np.testing.assert_array_equal(vy, ref_y)
