"""Eq. (9) checks and deviation sweeps (formctl.analysis.perturbation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formctl.analysis.perturbation import check_eq9, check_rollout, deviation_sweep, fit_gain
from formctl.builder import PipelineSpec, build_pipeline
from formctl.correctors import RandomResidual
from formctl.errors import ConfigError
from formctl.generators import random_scenario
from formctl.pipeline import Pipeline
from formctl.safety.gate import ResidualGate
from formctl.simulator import simulate
from formctl.world import build_world


@pytest.fixture(scope="module")
def world():
    return build_world([random_scenario(s) for s in range(3)])


def _rollout(world, corrector, gate=None, terms=()):
    base = build_pipeline(PipelineSpec())
    pipe = Pipeline(guidance=base.guidance, corrector=corrector, gate=gate or ResidualGate(), control_terms=terms,
                    projection=base.projection)
    return simulate(world, pipe, horizon=60, record_stages=True)


@dataclass
class Overshoot:
    """A corrector that deliberately returns three times the residual bound."""

    name: str = "overshoot"

    def residual(self, poses, world, u_guide):
        return np.full(u_guide.shape, 3.0) * world.bounds


@dataclass(frozen=True)
class Push:
    """A control term that adds a fixed push after the gate (it bypasses lambda)."""

    def apply(self, poses, controls, world):
        return controls + np.array([0.3, 0.0])


@dataclass(frozen=True)
class WideGate:
    """A gate that returns lambda = 1.5, above the range of Eq. (9)."""

    def gate(self, poses, world):
        return np.full(poses.shape[:2], 1.5)


def test_honest_random_corrector_satisfies_eq9(world):
    chk = check_rollout(_rollout(world, RandomResidual(0.7, seed=1)), world)
    assert chk.holds
    assert chk.max_excess <= 1e-9
    assert chk.steps == 3 * 60 * world.n_robots
    # no filter: only the clip changes the proposal, and it never increases ||u - u_guide|| beyond lambda ||u_res||
    assert chk.filter_change["max"] >= 0.0


def test_flags_corrector_exceeding_its_bound(world):
    chk = check_rollout(_rollout(world, Overshoot()), world)
    assert not chk.holds
    assert chk.residual_ok == 0.0
    assert len(chk.violations) > 0
    # the clip pulls the applied control back: it no longer shows lambda * ||u_res|| of the proposal
    assert chk.filter_change["changed"] > 0.5


def test_flags_term_that_bypasses_the_gate(world):
    chk = check_rollout(_rollout(world, RandomResidual(0.5, seed=2), terms=(Push(),)), world)
    assert not chk.holds
    assert chk.gate_ok < 1.0
    assert chk.max_excess > 0.1  # 0.3 m/s push / 1.4 m/s bound = 0.214, minus lambda * ||u_res|| where that is small


def test_flags_gate_out_of_range(world):
    chk = check_rollout(_rollout(world, RandomResidual(0.5, seed=3), gate=WideGate()), world)
    assert chk.lambda_ok == 0.0 and not chk.holds


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.2, 1.0))
def test_eq9_holds_for_any_composed_control(seed, lam_hi):
    rng = np.random.default_rng(seed)
    bounds = np.array([1.4, 2.2])
    ug = rng.normal(size=(2, 5, 4, 2))
    ur = rng.uniform(-1, 1, ug.shape) * bounds
    lam = rng.uniform(0.2, lam_hi, ug.shape[:-1])
    chk = check_eq9(ug, ur, lam, ug + lam[..., None] * ur, bounds, u_applied=ug + lam[..., None] * ur)
    assert chk.holds and chk.applied_within == 1.0 and chk.filter_change["max"] == 0.0
    # a 10 % larger step than allowed is flagged wherever the residual is non-zero
    bad = check_eq9(ug, ur, lam, ug + 1.1 * lam[..., None] * ur, bounds)
    assert bad.gate_ok == 0.0


def test_check_rejects_bad_shapes():
    with pytest.raises(ConfigError, match="u_res"):
        check_eq9(np.zeros((2, 3, 2)), np.zeros((2, 4, 2)), np.zeros((2, 3)), np.zeros((2, 3, 2)), np.array([1.0, 1.0]))


def test_fit_gain_closed_form():
    s = np.array([0.1, 0.2, 0.4])
    fit, bound = fit_gain(s, 3.0 * s)
    assert fit == pytest.approx(3.0) and bound == pytest.approx(3.0)
    fit, bound = fit_gain(s, np.array([0.3, 0.6, 2.0]))
    assert bound == pytest.approx(5.0) and 3.0 < fit < 5.0


def test_deviation_sweep_scales_with_bound_and_is_seeded(world):
    pipe = build_pipeline(PipelineSpec())
    a = deviation_sweep(world, pipe, bounds=(0.01, 0.2), draws=2, horizon=80, seed=5)
    b = deviation_sweep(world, pipe, bounds=(0.01, 0.2), draws=2, horizon=80, seed=5)
    np.testing.assert_array_equal(a.max_dev, b.max_dev)
    assert a.max_dev.shape == (2, 3, 2)
    assert np.all(a.max_dev > 0)
    assert a.max_dev[0].mean() < a.max_dev[1].mean()
    assert a.max_dev[0].max() < 0.2  # a 1 % residual keeps the loop within centimetres-decimetres
    assert all(c.holds for c in a.eq9)
    rows = a.rows()
    assert [r["beta"] for r in rows] == [0.01, 0.2]
    assert 0.0 <= rows[1]["within_linear"] <= 1.0


def test_deviation_sweep_gate_none_has_unit_lambda(world):
    sw = deviation_sweep(world, build_pipeline(PipelineSpec()), bounds=(0.1,), draws=1, horizon=30, gate="none")
    np.testing.assert_allclose(sw.mean_lambda, 1.0)


@pytest.mark.parametrize("kw", [{"bounds": (0.0,)}, {"bounds": (1.5,)}, {"draws": 0}, {"gate": "max"}])
def test_deviation_sweep_refuses_bad_input(world, kw):
    with pytest.raises(ConfigError):
        deviation_sweep(world, build_pipeline(PipelineSpec()), **kw)


def test_where_outside_reports_exit_points(world):
    sw = deviation_sweep(world, build_pipeline(PipelineSpec()), bounds=(0.02, 0.1, 1.0), draws=2, horizon=200)
    assert sw.dev_t.shape == (3, 3, 2, 201)
    np.testing.assert_allclose(sw.dev_t.max(-1), sw.max_dev)
    assert np.all(sw.dev_t[..., 0] == 0.0)  # same start state
    w = sw.where_outside()
    n_out = len(sw.outside())
    assert w["count"] == n_out
    if n_out:
        assert 0.2 <= w["median_lambda"] <= 1.0 and 0.0 <= w["near_obstacle"] <= 1.0


def test_bias_residual_is_constant_full_size_and_deviates_more(world):
    from formctl.analysis.perturbation import BiasResidual

    bias = BiasResidual(0.3, seed=4)
    ug = np.zeros((3, world.n_robots, 2))
    r1 = bias.residual(world.start, world, ug)
    np.testing.assert_array_equal(r1, bias.residual(world.start, world, ug))
    np.testing.assert_allclose(np.abs(r1), 0.3 * world.bounds * np.ones_like(r1))
    pipe = build_pipeline(PipelineSpec())
    rand = deviation_sweep(world, pipe, bounds=(0.05,), draws=2, horizon=100, gate="none")
    const = deviation_sweep(world, pipe, bounds=(0.05,), draws=2, horizon=100, gate="none", residual="bias")
    assert np.median(const.max_dev) > np.median(rand.max_dev)  # a bias does not average out
    with pytest.raises(ConfigError, match="residual"):
        deviation_sweep(world, pipe, residual="sine")
