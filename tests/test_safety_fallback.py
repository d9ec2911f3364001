"""The filters from states that already break a margin: no new contact, never worse than braking.

Every test applies the *returned* controls (heading rate included) with `unicycle_step`
through `formctl.safety.audit.audit_step`.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formctl.errors import StateError
from formctl.generators import paper_scenario, random_scenario
from formctl.safety.audit import audit_step, contact_clearances, margin_values, unsafe_states
from formctl.safety.barriers import BarrierParams
from formctl.safety.cbf_qp import make_central_filter, make_decentral_filter
from formctl.safety.solvers import DEFAULT_SOLVER, installed_solvers
from formctl.world import build_world

PARAMS = BarrierParams()
SOLVERS = installed_solvers()
WORLD = build_world([paper_scenario()] + [random_scenario(s) for s in range(5)])
BULK = build_world([paper_scenario()] + [random_scenario(s) for s in range(49)])


def _proposal(rng, poses, world):
    return rng.uniform(-1.0, 1.0, poses.shape[:2] + (2,)) * world.bounds


def _assert_never_worse(poses, res, world):
    a = audit_step(poses, res.controls, world, PARAMS)
    assert a.new_contacts.sum() == 0
    assert a.worse.sum() == 0
    assert a.cbf_broken.sum() == 0
    assert a.out_of_bounds.sum() == 0
    return a


def test_unsafe_states_break_a_margin_without_contact():
    poses = unsafe_states(WORLD, np.random.default_rng(0), PARAMS)
    assert (margin_values(poses, WORLD, PARAMS) < 0).any(-1).all()
    assert (contact_clearances(poses, WORLD, PARAMS) >= 0).all()


CASES = [("central", s) for s in SOLVERS] + [("decentral", s) for s in ["exact", *SOLVERS]]


@pytest.mark.parametrize("which,solver", CASES)
@settings(max_examples=8)
@given(seed=st.integers(0, 2**31))
def test_fallback_from_unsafe_starts_never_worsens(which, solver, seed):
    """Every installed backend, both filters: no new contact, nothing worse than braking, bounds held."""
    rng = np.random.default_rng(seed)
    poses = unsafe_states(WORLD, rng, PARAMS)
    make = make_central_filter if which == "central" else make_decentral_filter
    res = make(solver).filter(poses, _proposal(rng, poses, WORLD), WORLD)
    _assert_never_worse(poses, res, WORLD)


@pytest.mark.parametrize("make", [make_central_filter, make_decentral_filter])
@settings(max_examples=15)
@given(seed=st.integers(0, 2**31), spread=st.floats(0.05, 0.3))
def test_safe_starts_still_keep_every_barrier(make, seed, spread):
    rng = np.random.default_rng(seed)
    poses = WORLD.start.copy()
    poses[..., :2] += rng.normal(0.0, spread, poses.shape[:2] + (2,))
    poses[..., 2] = rng.uniform(-np.pi, np.pi, poses.shape[:2])
    safe = (margin_values(poses, WORLD, PARAMS) >= 0).all(-1)
    res = make().filter(poses, _proposal(rng, poses, WORLD), WORLD)
    a = audit_step(poses, res.controls, WORLD, PARAMS)
    assert a.cbf_broken[safe].sum() == 0 and a.out_of_bounds.sum() == 0
    assert (a.worst_after[safe] >= -1e-6).all()
    assert res.solved[safe].all()


def _bulk(make, solver, states, seed):
    rng = np.random.default_rng(seed)
    filt = make(solver)
    totals = np.zeros(5, dtype=int)
    done = 0
    while done < states:
        poses = unsafe_states(BULK, rng, PARAMS)
        res = filt.filter(poses, _proposal(rng, poses, BULK), BULK)
        a = audit_step(poses, res.controls, BULK, PARAMS)
        totals += [a.new_contacts.sum(), a.worse.sum(), a.cbf_broken.sum(), a.out_of_bounds.sum(), res.fallback.sum()]
        done += BULK.batch
    return totals


@pytest.mark.parametrize("make", [make_central_filter, make_decentral_filter])
def test_bulk_unsafe_starts_quick(make):
    """500 seeded unsafe starts per filter (the full 10 000 are the slow test below)."""
    contacts, worse, broken, bounds, fallbacks = _bulk(make, None, 500, seed=10)
    assert (contacts, worse, broken, bounds) == (0, 0, 0, 0)
    assert fallbacks > 0  # the fallback is exercised


@pytest.mark.slow
@pytest.mark.parametrize("make,solver", [(make_central_filter, DEFAULT_SOLVER), (make_decentral_filter, "exact")])
def test_bulk_unsafe_starts_10000(make, solver):
    contacts, worse, broken, bounds, fallbacks = _bulk(make, solver, 10_000, seed=0)
    assert (contacts, worse, broken, bounds) == (0, 0, 0, 0)
    assert fallbacks > 0


@pytest.mark.parametrize("make", [make_central_filter, make_decentral_filter])
def test_braking_is_the_answer_when_every_move_deepens_a_violation(make):
    """Two robots inside each other's margin, facing each other: any forward motion of one
    closes the gap, reversing opens it; the filter never closes it, and never makes contact."""
    world = build_world([paper_scenario()])
    poses = world.start.copy()
    x0, y0 = 0.0, -8.0
    gap = world.d_min + 0.01  # 1 cm outside contact, 2 cm inside the margin
    poses[0, 0] = [x0, y0, 0.0]
    poses[0, 1] = [x0 + gap, y0, np.pi]
    u = np.zeros((1, world.n_robots, 2))
    u[0, :2, 0] = world.v_max  # both propose to drive into the other
    res = make().filter(poses, u, world)
    _assert_never_worse(poses, res, world)
    assert res.controls[0, 0, 0] <= 1e-9 and res.controls[0, 1, 0] <= 1e-9


def test_reset_clears_the_warm_start_and_persistent_workspaces():
    for solver in ("osqp-persistent", DEFAULT_SOLVER):
        if solver not in SOLVERS:
            continue
        filt = make_central_filter(solver)
        rng = np.random.default_rng(3)
        poses = unsafe_states(WORLD, rng, PARAMS)
        u = _proposal(rng, poses, WORLD)
        first = filt.filter(poses, u, WORLD).controls
        assert filt._warm is not None
        filt.reset()
        assert filt._warm is None and filt._persistent is None
        np.testing.assert_allclose(filt.filter(poses, u, WORLD).controls, first, atol=1e-6)
    make_decentral_filter().reset()  # stateless, but the same interface


@pytest.mark.parametrize("make", [make_central_filter, make_decentral_filter])
def test_bad_inputs_raise_state_errors_naming_the_argument(make):
    filt = make()
    poses, u = WORLD.start.copy(), np.zeros(WORLD.start.shape[:2] + (2,))
    n = WORLD.n_robots
    with pytest.raises(StateError, match=r"poses must be batched.*poses\[None\]"):
        filt.filter(poses[0], u, WORLD)
    with pytest.raises(StateError, match=r"controls must be batched"):
        filt.filter(poses, u[0], WORLD)
    with pytest.raises(StateError, match=rf"poses must have shape \({WORLD.batch}, {n}, 3\)"):
        filt.filter(poses[..., :2], u, WORLD)
    with pytest.raises(StateError, match="controls must have shape"):
        filt.filter(poses, u[:, :5], WORLD)
    with pytest.raises(StateError, match="poses must have shape"):
        filt.filter(poses[:2], u[:2], WORLD)
    with pytest.raises(StateError, match="controls must be an array of real numbers"):
        filt.filter(poses, u.astype(complex), WORLD)
    with pytest.raises(StateError, match="poses must be an array of real numbers"):
        filt.filter(np.array("x"), u, WORLD)
    bad = u.copy()
    bad[2, 7, 1] = np.inf
    with pytest.raises(StateError, match="controls of robot 7 in environment 2"):
        filt.filter(poses, bad, WORLD)
    bad = poses.copy()
    bad[1, 4, 2] = np.nan
    with pytest.raises(StateError, match="poses of robot 4 in environment 1"):
        filt.filter(bad, u, WORLD)
    # lists and integer arrays are accepted (converted), not a numba typing error
    res = filt.filter(poses.tolist(), np.zeros(u.shape, dtype=int), WORLD)
    assert res.controls.shape == u.shape
