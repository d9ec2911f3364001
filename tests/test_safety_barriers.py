"""Barrier functions, their gradients, and the exactness of the linear discrete-time CBF rows."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formctl.dynamics import unicycle_step
from formctl.errors import ConfigError
from formctl.formations import FormationSet
from formctl.generators import paper_scenario, random_scenario
from formctl.safety.barriers import (
    BarrierParams,
    barrier_values,
    central_rows,
    decentral_rows,
    group_barrier,
    obstacle_barrier,
    pair_barrier,
    workspace_barrier,
)
from formctl.world import build_world

PARAMS = BarrierParams()


@pytest.fixture(scope="module")
def world():
    return build_world([paper_scenario(), random_scenario(3)])


def _flat(values: dict) -> np.ndarray:
    b = values["pair"].shape[0]
    return np.concatenate([values[k].reshape(b, -1) for k in ("pair", "obstacle", "group", "workspace")], axis=1)


def _random_poses(world, seed, spread=0.4):
    rng = np.random.default_rng(seed)
    poses = world.start + np.concatenate(
        [rng.normal(0, spread, world.start.shape[:2] + (2,)), rng.uniform(-np.pi, np.pi, world.start.shape[:2] + (1,))],
        axis=-1,
    )
    return poses


def test_pair_barrier_closed_form():
    p = np.array([[[0.0, 0.0], [3.0, 4.0]]])
    h, g = pair_barrier(p, 1.0)
    assert h[0, 0, 1] == pytest.approx(4.0) and h[0, 1, 0] == pytest.approx(4.0)
    assert np.isinf(h[0, 0, 0]) and np.isinf(h[0, 1, 1])
    np.testing.assert_allclose(g[0, 0, 1], [-0.6, -0.8])
    np.testing.assert_allclose(g[0, 1, 0], [0.6, 0.8])


def test_obstacle_group_workspace_closed_form():
    p = np.array([[[2.0, 0.0, 0.3], [0.0, -9.0, 0.0]]])
    obs = np.array([[[0.0, 0.0, 1.0]]])
    h, g = obstacle_barrier(p, obs, 0.3)
    np.testing.assert_allclose(h[0, :, 0], [2.0 - 1.3, 9.0 - 1.3])
    np.testing.assert_allclose(g[0, 0, 0], [1.0, 0.0])
    hw, gw = workspace_barrier(p, np.array([-10.0, 10.0, -10.0, 10.0]), 0.15)
    np.testing.assert_allclose(hw[0, 1], [9.85, 9.85, 0.85, 18.85])
    assert gw.shape == (1, 2, 4, 2)
    fs = FormationSet.from_templates([np.zeros((1, 2)), np.zeros((1, 2))])
    hg, gg = group_barrier(p, fs, 2.5)
    assert hg[0, 0, 1] == pytest.approx(np.hypot(2.0, 9.0) - 2.5)
    np.testing.assert_allclose(gg[0, 0, 1], np.array([2.0, 9.0]) / np.hypot(2.0, 9.0))


@given(st.integers(0, 10_000))
def test_gradients_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-5, 5, (2, 5, 2))
    obs = np.concatenate([rng.uniform(-5, 5, (2, 3, 2)), rng.uniform(0.5, 1.5, (2, 3, 1))], axis=-1)
    fs = FormationSet.from_templates([np.zeros((2, 2)), np.zeros((3, 2))])
    eps = 1e-6
    with np.errstate(invalid="ignore"):
        _check_fd(p, obs, fs, eps)


def _check_fd(p, obs, fs, eps):
    for i in range(5):
        for k in range(2):
            dp = np.zeros_like(p)
            dp[:, i, k] = eps
            hp0, gp = pair_barrier(p, 0.3)
            hp1, _ = pair_barrier(p + dp, 0.3)
            fd = np.where(np.isfinite(hp0), (hp1 - hp0) / eps, 0.0)[:, i, :]
            np.testing.assert_allclose(fd, gp[:, i, :, k], atol=1e-4)
            ho0, go = obstacle_barrier(p, obs, 0.3)
            ho1, _ = obstacle_barrier(p + dp, obs, 0.3)
            np.testing.assert_allclose((ho1 - ho0)[:, i] / eps, go[:, i, :, k], atol=1e-4)
            hg0, gg = group_barrier(p, fs, 2.5)
            hg1, _ = group_barrier(p + dp, fs, 2.5)
            m = fs.group[i]
            other = 1 - m
            fd = (hg1 - hg0)[:, m, other] / eps
            np.testing.assert_allclose(fd, gg[:, m, other, k] / fs.counts[m], atol=1e-4)


@given(st.integers(0, 10_000), st.floats(0.05, 1.0))
def test_rows_lower_bound_the_exact_next_step_barrier(seed, gamma):
    """For any speeds (and any heading rates) the linear row underestimates the true next-step
    margin h_{k+1} - (1 - gamma) h_k: the rows are sufficient, exactly, for the Euler plant."""
    world = build_world([paper_scenario(), random_scenario(3)])
    params = BarrierParams(gamma=gamma)
    poses = _random_poses(world, seed)
    rng = np.random.default_rng(seed + 1)
    u = rng.uniform(-1, 1, poses.shape[:2] + (2,)) * world.bounds
    rows = central_rows(poses, world, params)
    h0 = _flat(barrier_values(poses, world, params))
    np.testing.assert_allclose(rows.h, h0, atol=1e-12)
    h1 = _flat(barrier_values(unicycle_step(poses, u, world.dt), world, params))
    linear = np.einsum("brn,bn->br", rows.A, u[..., 0]) - rows.b
    assert np.all(h1 - (1 - gamma) * h0 >= linear - 1e-9)
    # the workspace rows are affine, so there the bound is an equality
    ws = rows.kind == 3
    np.testing.assert_allclose((h1 - (1 - gamma) * h0)[:, ws], linear[:, ws], atol=1e-9)


def test_zero_speed_satisfies_every_row_of_a_safe_state(world):
    rows = central_rows(world.start, world, PARAMS)
    assert (rows.h >= 0).all()
    assert (rows.b <= 0).all()


@given(st.integers(0, 10_000))
def test_decentral_shares_add_up_to_the_joint_rows(seed):
    """Robot i's pair row and robot j's pair row sum to the central row of (i, j); a formation pair's
    shares sum over its robots to the central group row: meeting one's own rows implies the joint ones."""
    world = build_world([random_scenario(seed % 50)])
    poses = _random_poses(world, seed)
    c = central_rows(poses, world, PARAMS)
    d = decentral_rows(poses, world, PARAMS, sensing_radius=1e9)
    n, m = world.n_robots, world.formations.n_formations
    iu = np.triu_indices(n, 1)
    pair = c.kind == 0
    np.testing.assert_allclose(c.A[0, pair][np.arange(len(iu[0])), iu[0]], d.A[0, iu[0], iu[1]])
    np.testing.assert_allclose(c.A[0, pair][np.arange(len(iu[0])), iu[1]], d.A[0, iu[1], iu[0]])
    np.testing.assert_allclose(c.b[0, pair], d.b[0, iu[0], iu[1]] + d.b[0, iu[1], iu[0]])
    grp = c.kind == 2
    gu = np.triu_indices(m, 1)
    g0 = n + world.obstacles.shape[1]  # offset of the group rows in the decentral layout
    for q, (a, bb) in enumerate(zip(*gu)):
        ia, ib = world.group == a, world.group == bb
        np.testing.assert_allclose(c.A[0, grp][q, ia], d.A[0, ia, g0 + bb])
        np.testing.assert_allclose(c.A[0, grp][q, ib], d.A[0, ib, g0 + a])
        total = d.b[0, ia, g0 + bb].sum() + d.b[0, ib, g0 + a].sum()
        assert total == pytest.approx(c.b[0, grp][q])


def test_decentral_masks_unsensed_neighbours(world):
    d = decentral_rows(world.start, world, PARAMS, sensing_radius=1.0)
    n = world.n_robots
    dist = np.linalg.norm(world.start[:, :, None, :2] - world.start[:, None, :, :2], axis=-1)
    far = dist > 1.0
    assert np.all(d.b[..., :n][far] == -np.inf) and np.all(d.A[..., :n][far] == 0)
    near = ~far & ~np.eye(n, dtype=bool)
    assert np.all(np.isfinite(d.b[..., :n][near]))


def test_params_validated():
    with pytest.raises(ConfigError, match="gamma"):
        BarrierParams(gamma=0.0)
    with pytest.raises(ConfigError, match="buffer"):
        BarrierParams(buffer=-0.1)


@given(st.integers(0, 10_000), st.booleans())
def test_compiled_rows_equal_the_numpy_reference(seed, workspace):
    from formctl.safety.cbf_qp import _central_kernel_rows, _interval, make_decentral_filter

    world = build_world([paper_scenario(), random_scenario(3)])
    params = BarrierParams(workspace=workspace)
    poses = _random_poses(world, seed)
    v = np.random.default_rng(seed).uniform(-1.4, 1.4, poses.shape[:2])
    ref = central_rows(poses, world, params)
    A, h, needed, margin = _central_kernel_rows(poses, v, world, params)
    np.testing.assert_allclose(A, ref.A, atol=1e-14)
    np.testing.assert_allclose(h, ref.h, atol=1e-12)
    np.testing.assert_allclose(margin, np.einsum("brn,bn->br", ref.A, v) - ref.b, atol=1e-12)
    np.testing.assert_array_equal(needed, -1.4 * np.abs(ref.A).sum(-1) < ref.b)
    filt = make_decentral_filter(workspace=workspace)
    out, feasible, _, _ = filt._kernel(poses, v, world)
    d = decentral_rows(poses, world, params, filt.sensing_radius)
    lo, hi, bad = _interval(d.A, d.b, world.v_max)
    np.testing.assert_array_equal(feasible, (lo <= hi + 1e-6) & ~bad)
    np.testing.assert_allclose(out, np.clip(v, lo, np.maximum(lo, hi)), atol=1e-12)


@given(st.integers(0, 10_000), st.booleans())
def test_structural_pattern_covers_every_coefficient(seed, workspace):
    from formctl.safety.barriers import central_pattern

    world = build_world([paper_scenario(), random_scenario(3)])
    params = BarrierParams(workspace=workspace)
    rows = central_rows(_random_poses(world, seed), world, params)
    pattern = central_pattern(world, params)
    assert pattern.shape == rows.A.shape[1:]
    assert not np.any((rows.A != 0) & ~pattern)
    assert pattern.sum() < pattern.size / 3  # sparse: what a set-up-once sparse backend relies on
