import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from formctl.dynamics import GaussianDisturbance, check_finite, clip_controls, unicycle_step, wrap_angle
from formctl.errors import StateError

finite = st.floats(-50, 50, allow_nan=False)


@given(arrays(float, (7,), elements=st.floats(-100, 100, allow_nan=False)))
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-9)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-9)


def test_wrap_angle_boundaries():
    assert wrap_angle(np.array(np.pi)) == np.pi
    assert wrap_angle(np.array(-np.pi)) == np.pi
    assert wrap_angle(np.array(3 * np.pi)) == pytest.approx(np.pi)
    edge = np.array([-3 * np.pi, 5 * np.pi, np.nextafter(np.pi, 4), np.nextafter(-np.pi, -4), 1e6, -1e6, 0.0])
    w = wrap_angle(edge)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.exp(1j * w), np.exp(1j * edge), atol=1e-9)


def test_unicycle_straight_line_and_turn():
    poses = np.array([[[1.0, 2.0, 0.0], [0.0, 0.0, np.pi / 2]]])
    u = np.array([[[1.0, 0.0], [2.0, 1.0]]])
    nxt = unicycle_step(poses, u, 0.2)
    np.testing.assert_allclose(nxt[0, 0], [1.2, 2.0, 0.0])
    np.testing.assert_allclose(nxt[0, 1], [0.0, 0.4, np.pi / 2 + 0.2], atol=1e-15)


@given(arrays(float, (3, 4, 3), elements=finite), arrays(float, (3, 4, 2), elements=finite))
def test_unicycle_batched_equals_per_robot(poses, u):
    out = unicycle_step(poses, u, 0.2)
    for b in range(3):
        for i in range(4):
            x, y, th = poses[b, i]
            v, w = u[b, i]
            ref = [x + v * np.cos(th) * 0.2, y + v * np.sin(th) * 0.2, wrap_angle(np.array(th + w * 0.2))]
            np.testing.assert_allclose(out[b, i], ref, atol=1e-12)


@given(arrays(float, (2, 5, 2), elements=finite))
def test_clip_controls_bounds(u):
    c = clip_controls(u, 1.4, 2.2)
    assert np.all(np.abs(c[..., 0]) <= 1.4) and np.all(np.abs(c[..., 1]) <= 2.2)
    inside = (np.abs(u[..., 0]) <= 1.4) & (np.abs(u[..., 1]) <= 2.2)
    np.testing.assert_array_equal(c[inside], u[inside])


def test_disturbance_statistics_and_seed():
    d = GaussianDisturbance(0.005, 0.003)
    a = d.sample(np.random.default_rng(1), (400, 12, 3))
    b = d.sample(np.random.default_rng(1), (400, 12, 3))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a[..., :2].std(), 0.005, rtol=0.03)
    np.testing.assert_allclose(a[..., 2].std(), 0.003, rtol=0.03)
    assert abs(a.mean()) < 1e-4


def test_per_env_generators_independent_of_batch():
    d = GaussianDisturbance()
    gens = [np.random.default_rng(s) for s in (3, 4)]
    both = d.sample(gens, (2, 12, 3))
    alone = d.sample([np.random.default_rng(4)], (1, 12, 3))
    np.testing.assert_array_equal(both[1], alone[0])
    with pytest.raises(StateError, match="one generator per environment"):
        d.sample(gens, (3, 12, 3))


def test_check_finite_names_robot():
    a = np.zeros((2, 4, 3))
    a[1, 2, 0] = np.nan
    with pytest.raises(StateError, match="robot 2 in environment 1"):
        check_finite(a, "pose")
