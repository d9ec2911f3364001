"""Scaling: scenario families, the block-sparse central filter, the culled planner (no timings here;
the curves are `benchmarks/bench_scale.py`)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formctl.errors import ConfigError
from formctl.families import grid_crossing, make_family, ring
from formctl.generators import paper_scenario, random_scenario
from formctl.guidance.paths import _segment_clear, plan_paths, segment_clear
from formctl.kabsch import kabsch_align
from formctl.safety.audit import audit_step, margin_values, unsafe_states
from formctl.safety.barriers import BarrierParams, central_rows
from formctl.safety.blocks import culled_rows
from formctl.safety.cbf_qp import make_central_filter
from formctl.scenario import validate_scenario
from formctl.world import build_world

PARAMS = BarrierParams()
DENSE = 10**9


@pytest.mark.parametrize("name", ["grid-crossing", "ring"])
@pytest.mark.parametrize("size", [3, 12, 48])
def test_families_are_valid_seeded_and_sized(name, size):
    a, b = make_family(name, 7, size), make_family(name, 7, size)
    assert a == b and a != make_family(name, 8, size)
    validate_scenario(a)
    assert len(a.formations) == size
    assert sum(len(f.template()) for f in a.formations) == 4 * size  # size is a multiple of 3


def test_grid_crossing_keeps_the_density_and_crosses_in_quads():
    small, large = grid_crossing(0, 12), grid_crossing(0, 48)
    area = [(c.scenario.workspace[1] - c.scenario.workspace[0]) * (c.scenario.workspace[3] - c.scenario.workspace[2])
            for c in (small, large)]
    assert 0.5 < (48 / area[1]) / (12 / area[0]) < 2.0
    for f in large.formations:  # every goal is the diagonal partner cell of the start's quad
        assert 4.5 * np.sqrt(2) - 1.0 < np.hypot(f.goal[0] - f.start[0], f.goal[1] - f.start[1]) < 4.5 * np.sqrt(2) + 1.0


def test_unknown_family_and_bad_sizes_are_refused():
    with pytest.raises(ConfigError, match="known: grid-crossing, ring, gap"):
        make_family("spiral", 0, 3)
    with pytest.raises(ConfigError):
        grid_crossing(0, 0)
    with pytest.raises(ConfigError):
        ring(0, 6, n_obstacles=200)


def _perturbed(world, rng, spread):
    poses = world.start.copy()
    poses[..., :2] += rng.normal(0.0, spread, poses.shape[:2] + (2,))
    poses[..., 2] = rng.uniform(-np.pi, np.pi, poses.shape[:2])
    return poses


def _worlds(seed, m):
    """Two environments of a tight grid crossing or of a ring (perturbed independently)."""
    cfg = grid_crossing(seed, m, spacing=3.6) if seed % 2 else ring(seed, m, spacing=3.5, min_radius=6.0, n_obstacles=2)
    return build_world([cfg, cfg])


def _assert_same_filter(seed, m, spread, ref_filter, got_filter):
    """Same controls (1e-9), same solved flags and active rows, wherever the reference's hard QP holds."""
    world = _worlds(seed % 1000, m)
    rng = np.random.default_rng(seed)
    poses = _perturbed(world, rng, spread)
    u = rng.uniform(-1.0, 1.0, poses.shape[:2] + (2,)) * world.bounds
    ref = ref_filter.filter(poses, u, world)
    got = got_filter.filter(poses, u, world)
    ok = ref.solved
    np.testing.assert_allclose(got.controls[ok], ref.controls[ok], rtol=0, atol=1e-9)
    assert (got.solved == ref.solved).all()
    assert (got.active[ok] == ref.active[ok]).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), m=st.integers(2, 12), spread=st.floats(0.0, 0.4))
def test_block_filter_equals_the_dense_filter(seed, m, spread):
    _assert_same_filter(seed, m, spread, make_central_filter(block_above=DENSE), make_central_filter(block_above=0))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31), m=st.integers(2, 12), spread=st.floats(0.0, 0.4))
def test_block_filter_batched_backend_equals_daqp(seed, m, spread):
    """The block QPs through ``solver="batched"`` give DAQP's answers."""
    _assert_same_filter(seed, m, spread, make_central_filter("daqp", block_above=0),
                        make_central_filter("batched", block_above=0))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31), m=st.integers(2, 10))
def test_culled_rows_are_the_needed_dense_rows(seed, m):
    world = _worlds(seed % 1000, m)
    rng = np.random.default_rng(seed)
    poses = _perturbed(world, rng, 0.3)
    v = rng.uniform(-world.v_max, world.v_max, poses.shape[:2])
    dense = central_rows(poses, world, PARAMS)
    needed = -world.v_max * np.abs(dense.A).sum(-1) < dense.b
    rows = culled_rows(poses, v, world, PARAMS)
    for e in range(world.batch):
        mine = rows.env == e
        want = np.sort(dense.h[e][needed[e]])
        np.testing.assert_allclose(np.sort(rows.h[mine]), want, rtol=0, atol=1e-12)
        lhs = dense.A[e][needed[e]] @ v[e] - dense.b[e][needed[e]]
        np.testing.assert_allclose(np.sort(rows.margin[mine]), np.sort(lhs), rtol=0, atol=1e-12)


def test_paper_sized_worlds_keep_the_single_qp():
    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(5)])
    rng = np.random.default_rng(0)
    poses = _perturbed(world, rng, 0.2)
    u = rng.uniform(-1.0, 1.0, poses.shape[:2] + (2,)) * world.bounds
    a = make_central_filter().filter(poses, u, world).controls
    b = make_central_filter(block_above=DENSE).filter(poses, u, world).controls
    assert world.n_robots < make_central_filter().block_above
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("m", [24, 48])
def test_block_filter_keeps_every_barrier_on_large_worlds(m):
    world = build_world([grid_crossing(m, m, spacing=3.6)] * 2)
    filt = make_central_filter()
    rng = np.random.default_rng(m)
    for _ in range(3):
        poses = _perturbed(world, rng, 0.25)
        safe = (margin_values(poses, world, PARAMS) >= 0).all(-1)
        res = filt.filter(poses, rng.uniform(-1.0, 1.0, poses.shape[:2] + (2,)) * world.bounds, world)
        a = audit_step(poses, res.controls, world, PARAMS)
        assert a.cbf_broken[safe].sum() == 0 and a.out_of_bounds.sum() == 0 and a.new_contacts.sum() == 0
        assert res.solved[safe].all()


@pytest.mark.parametrize("m", [24, 48])
def test_block_fallback_never_worsens_on_large_unsafe_worlds(m):
    """Crowded starts that break margins: the per-block fallback keeps every never-worse guarantee."""
    world = build_world([grid_crossing(m, m, spacing=3.6)] * 4)
    rng = np.random.default_rng(1)
    filt = make_central_filter()
    fallbacks = 0
    for _ in range(4):
        poses = unsafe_states(world, rng, PARAMS)
        res = filt.filter(poses, rng.uniform(-1.0, 1.0, poses.shape[:2] + (2,)) * world.bounds, world)
        a = audit_step(poses, res.controls, world, PARAMS)
        assert (a.new_contacts.sum(), a.worse.sum(), a.cbf_broken.sum(), a.out_of_bounds.sum()) == (0, 0, 0, 0)
        fallbacks += res.fallback.sum()
    assert fallbacks > 0


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), p=st.integers(1, 12), q=st.integers(1, 12), nl=st.integers(0, 6))
def test_compiled_segment_test_equals_the_dense_reference(seed, p, q, nl):
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(-6, 6, (p, 2)), rng.uniform(-6, 6, (q, 2))
    c, r = rng.uniform(-6, 6, (nl, 2)), rng.uniform(0.1, 3.0, nl)
    np.testing.assert_array_equal(segment_clear(a, b, c, r), _segment_clear(a, b, c, r))


@pytest.mark.parametrize("worlds", [
    [[paper_scenario()] + [random_scenario(s) for s in range(12)]],
    [[grid_crossing(s, 12, obstacle_density=1.0)] for s in range(3)],
    [[ring(s, 9, n_obstacles=5)] for s in range(3)],
])
def test_culled_planner_equals_the_dense_planner(worlds):
    """Same waypoints, bit for bit (culled test, shared obstacle graph vs the dense reference)."""
    for cfgs in worlds:
        world = build_world(cfgs)
        start = kabsch_align(world.start, world.formations).centroid
        np.testing.assert_array_equal(plan_paths(world, start), plan_paths(world, start, dense=True))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), spread=st.floats(0.0, 0.6), size=st.floats(0.01, 1.0))
def test_compiled_safe_fraction_equals_the_numpy_reference(seed, spread, size):
    from formctl.safety.projection import safe_step_fraction

    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(5)])
    rng = np.random.default_rng(seed)
    poses = _perturbed(world, rng, spread)
    step = rng.normal(0.0, size, poses.shape[:2] + (2,))
    np.testing.assert_array_equal(safe_step_fraction(poses, step, world, PARAMS),
                                  safe_step_fraction(poses, step, world, PARAMS, compiled=False))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31), m=st.integers(2, 12), spread=st.floats(0.0, 0.8))
def test_compiled_safe_projection_fractions_equal_the_numpy_reference(seed, m, spread):
    """The whole `SafeKabschProjection.fractions`, formation rule included, bit for bit."""
    from formctl.safety.projection import SafeKabschProjection

    world = _worlds(seed % 1000, m)
    poses = _perturbed(world, np.random.default_rng(seed), spread)
    proj = SafeKabschProjection()
    np.testing.assert_array_equal(proj.fractions(poses, world), proj.fractions(poses, world, compiled=False))
