"""Linear analysis (formctl.analysis.linear): known-answer gains, casadi model vs the simulator."""

from __future__ import annotations

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formctl.analysis.linear import (
    compare_nonlinear,
    hinf_gain,
    linear_report,
    linearize,
    minimal,
    peak_gain,
    rms_gain,
    worst_case_input,
)
from formctl.errors import ConfigError
from formctl.formations import template
from formctl.guidance.potential_field import PotentialFieldGains, PotentialFieldGuidance
from formctl.kabsch import KabschProjection
from formctl.pipeline import Pipeline
from formctl.scenario import FormationSpec, ScenarioConfig
from formctl.simulator import simulate
from formctl.world import build_world

DT = 0.2


def _simulate_linear(a, b, c, w):
    """Our own loop for x+ = A x + B w, y = C x, x0 = 0; w is (m, T); returns y (p, T+1)."""
    x = np.zeros(a.shape[0])
    ys = [c @ x]
    for k in range(w.shape[1]):
        x = a @ x + b @ w[:, k]
        ys.append(c @ x)
    return np.array(ys).T


def _random_stable(rng, n=3, m=2, p=2):
    a = rng.normal(size=(n, n))
    a *= 0.9 / max(np.abs(np.linalg.eigvals(a)).max(), 1e-9)
    return a, rng.normal(size=(n, m)), rng.normal(size=(p, n))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(5, 40))
def test_bounded_input_deviation_matches_python_control_bound(seed, steps):
    """Known answer: |y_k| <= sum_j |C A^j B| * wbar, attained by the sign-aligned input."""
    rng = np.random.default_rng(seed)
    a, b, c = _random_stable(rng)
    sys = control.ss(a, b, c, np.zeros((2, 2)), DT)
    wbar = 0.3
    bound = peak_gain(sys, steps) * wbar
    for _ in range(20):
        y = _simulate_linear(a, b, c, rng.uniform(-wbar, wbar, (2, steps)))
        assert np.all(np.abs(y).max(axis=1) <= bound + 1e-12)
    for out in range(2):
        y = _simulate_linear(a, b, c, wbar * worst_case_input(sys, steps, out))
        assert abs(y[out, steps]) == pytest.approx(bound[out], rel=1e-9)


def test_rms_gain_matches_monte_carlo():
    rng = np.random.default_rng(0)
    a, b, c = _random_stable(rng)
    sys = control.ss(a, b, c, np.zeros((2, 2)), DT)
    steps, draws = 30, 4000
    w = rng.uniform(-1, 1, (draws, 2, steps))
    x = np.zeros((draws, 3))
    for k in range(steps):
        x = x @ a.T + w[:, :, k] @ b.T
    rms = np.sqrt(((x @ c.T) ** 2).mean(0))
    np.testing.assert_allclose(rms, rms_gain(sys, steps), rtol=0.05)


def test_hinf_gain_closed_form_and_l2_inequality():
    # G(z) = 1 / (z - 0.5): peak at z = 1, |G| = 2
    sys = control.ss([[0.5]], [[1.0]], [[1.0]], [[0.0]], DT)
    assert hinf_gain(sys) == pytest.approx(2.0, rel=1e-9)
    rng = np.random.default_rng(1)
    a, b, c = _random_stable(rng)
    g = hinf_gain(control.ss(a, b, c, np.zeros((2, 2)), DT))
    for _ in range(10):
        w = rng.normal(size=(2, 200))
        y = _simulate_linear(a, b, c, w)
        assert np.linalg.norm(y) <= g * np.linalg.norm(w) + 1e-9
    assert hinf_gain(control.ss([[1.0]], [[1.0]], [[1.0]], [[0.0]], DT)) == float("inf")


def test_minimal_removes_a_mode_that_does_not_reach_the_output():
    a = np.diag([1.0, 0.5])  # the integrator is unobservable
    sys = control.ss(a, np.ones((2, 1)), [[0.0, 1.0]], [[0.0]], DT)
    red = minimal(sys)
    assert red.nstates == 1
    assert np.allclose(red.poles(), [0.5])
    assert hinf_gain(red) == pytest.approx(2.0, rel=1e-9)


def _free_world(shape, start=(-6.0, 1.0), goal=(7.0, -2.0)):
    cfg = ScenarioConfig(formations=(FormationSpec(start=start, goal=goal, shape=shape, scale=1.2),))
    return build_world(cfg)


@pytest.mark.parametrize("shape", ["triangle", "square", "x"])
@pytest.mark.parametrize("alpha", [0.0, 0.8])
def test_casadi_step_equals_the_simulator(shape, alpha):
    world = _free_world(shape)
    rng = np.random.default_rng(2)
    start = world.start.copy()
    start[..., :2] += rng.normal(scale=0.05, size=start[..., :2].shape)
    start[..., 2] += rng.normal(scale=0.2, size=start[..., 2].shape)
    pipe = Pipeline(guidance=PotentialFieldGuidance(), projection=KabschProjection(alpha) if alpha else None)
    roll = simulate(world, pipe, start=start, horizon=1)
    from formctl.analysis.linear import closed_loop_map

    f = closed_loop_map(world.formations.offsets, world.goals[0, 0], alpha=alpha)
    nxt = np.array(f(start[0].ravel(), np.zeros(2 * world.n_robots))).ravel().reshape(-1, 3)
    np.testing.assert_allclose(nxt, roll.poses[0, 1], atol=1e-12)


def test_moving_and_goal_poles_match_closed_form():
    g = PotentialFieldGains()
    dist = 10.0
    lm = linearize(template("square", 1.2), point="moving", distance=dist)
    poles = lm.sys.poles()
    # cross-track block [[1, dt v], [-dt k / D, 1 - dt k]]
    blk = np.array([[1.0, DT * g.cruise_speed], [-DT * g.k_heading / dist, 1 - DT * g.k_heading]])
    for z in np.linalg.eigvals(blk):
        assert np.min(np.abs(poles - z)) < 1e-9
    assert np.sum(np.abs(np.abs(poles) - 1) < 1e-9) == 2  # along-track (saturated speed) and rigid rotation
    lg = linearize(template("square", 1.2), point="goal", distance=0.5)
    assert np.min(np.abs(lg.sys.poles() - (1 - DT * g.cruise_speed / g.slow_radius))) < 1e-9


def test_shape_gain_closed_form():
    # the shape error obeys e+ = (1 - alpha)(e + dt B w): l2 gain (1 - alpha) dt v_max / alpha
    rep = linear_report(template("triangle", 1.2), alpha=0.8, steps=200)
    assert rep["moving"]["shape"]["hinf"] == pytest.approx(0.2 * DT * 1.4 / 0.8, rel=1e-6)
    assert rep["moving"]["along"]["hinf"] == float("inf")
    assert np.isfinite(rep["moving"]["cross"]["hinf"])


def test_linear_prediction_matches_nonlinear_for_small_residuals():
    lm = linearize(template("x", 1.2), distance=14.0)
    cmp = compare_nonlinear(lm, 0.02, 40, draws=100, seed=3)
    assert cmp["rel_diff"] < 0.1
    assert cmp["shape_rms"] == pytest.approx(cmp["shape_rms_linear"], rel=0.1)
    assert cmp["cross_rms"] == pytest.approx(cmp["cross_rms_linear"], rel=0.35)
    assert cmp["cross_worst"] <= cmp["cross_peak_bound"]


def test_linearize_refuses_bad_input():
    with pytest.raises(ConfigError, match="point"):
        linearize(template("square", 1.2), point="orbit")
    with pytest.raises(ConfigError, match="distance"):
        linearize(template("square", 1.2), distance=-1.0)
    with pytest.raises(ConfigError, match="offsets"):
        linearize(template("square", 0.3))
    with pytest.raises(ConfigError, match="steps"):
        peak_gain(control.ss([[0.5]], [[1.0]], [[1.0]], [[0.0]], DT), 0)


@pytest.mark.parametrize("alpha", [0.0, 0.8])
def test_casadi_jacobians_equal_finite_differences_of_the_real_pipeline(alpha):
    import casadi as ca

    from formctl.analysis.linear import closed_loop_map, model_summary, pipeline_model, pipeline_step_jacobians

    world = _free_world("square", start=(-5.0, 0.5), goal=(6.0, -1.0))
    pipe = Pipeline(guidance=PotentialFieldGuidance(), projection=KabschProjection(alpha) if alpha else None)
    a, b, x_ref = pipeline_step_jacobians(world, pipe, warmup=3)
    f = closed_loop_map(world.formations.offsets, world.goals[0, 0], alpha=alpha)
    x, w = ca.SX.sym("x", x_ref.size), ca.SX.sym("w", 8)
    a_cas = np.array(ca.Function("A", [x, w], [ca.jacobian(f(x, w), x)])(x_ref, np.zeros(8)))
    b_cas = np.array(ca.Function("B", [x, w], [ca.jacobian(f(x, w), w)])(x_ref, np.zeros(8)))
    np.testing.assert_allclose(a, a_cas, atol=1e-7)
    np.testing.assert_allclose(b, b_cas, atol=1e-7)
    summary = model_summary(pipeline_model(world, pipe, warmup=3), 1)
    assert summary["unstable"] == 0
    if alpha:
        assert summary["shape_hinf"] == pytest.approx((1 - alpha) * DT * 1.4 / alpha, rel=1e-5)
