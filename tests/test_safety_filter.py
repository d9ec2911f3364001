"""The CBF-QP safety filters: constraint satisfaction, pass-through, fallbacks, errors, closed loop."""

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from formctl.builder import PipelineSpec, build_pipeline
from formctl.dynamics import unicycle_step
from formctl.errors import ConfigError, SolverNotFoundError, StateError
from formctl.generators import paper_scenario, random_scenario
from formctl.pipeline import FilterResult, Pipeline, SafetyFilter
from formctl.safety.barriers import BarrierParams, barrier_values, central_rows
from formctl.safety.cbf_qp import make_central_filter, make_decentral_filter, row_violation
from formctl.safety.solvers import DEFAULT_SOLVER, installed_solvers
from formctl.simulator import simulate
from formctl.world import build_world

PARAMS = BarrierParams()
SOLVERS = installed_solvers()
WORLD = build_world([paper_scenario(), random_scenario(7)])


def _flat(values: dict) -> np.ndarray:
    b = values["pair"].shape[0]
    return np.concatenate([values[k].reshape(b, -1) for k in ("pair", "obstacle", "group", "workspace")], axis=1)


def _instance(seed: int, spread: float = 0.3):
    """Random poses near the starts (robots within reach of each other) and full-speed proposals."""
    rng = np.random.default_rng(seed)
    shape = WORLD.start.shape[:2]
    poses = WORLD.start.copy()
    poses[..., :2] += rng.normal(0.0, spread, shape + (2,))
    poses[..., 2] = rng.uniform(-np.pi, np.pi, shape)
    u = rng.uniform(-1.0, 1.0, shape + (2,)) * WORLD.bounds
    return poses, u


def _assert_certified(poses, u_in, res: FilterResult, world=WORLD, params=PARAMS):
    u = res.controls
    assert u.shape == u_in.shape
    assert np.all(np.abs(u[..., 0]) <= world.v_max + 1e-9)
    assert np.all(np.abs(u[..., 1]) <= world.omega_max + 1e-9)
    rows = central_rows(poses, world, params)  # rebuilt here, independent of the filter's own check
    assert row_violation(rows.A, rows.b, u[..., 0]).max() <= 1e-6
    h0 = _flat(barrier_values(poses, world, params))
    h1 = _flat(barrier_values(unicycle_step(poses, u, world.dt), world, params))
    assert np.all(h1 >= (1 - params.gamma) * h0 - 1e-6)
    assert np.all(h1 >= -1e-6)


@pytest.mark.parametrize("solver", SOLVERS)
@settings(max_examples=15)
@given(seed=st.integers(0, 100_000))
def test_central_filter_certifies_random_feasible_instances(solver, seed):
    poses, u = _instance(seed)
    assume((_flat(barrier_values(poses, WORLD, PARAMS)) >= 0).all())
    res = make_central_filter(solver).filter(poses, u, WORLD)
    assert res.solved.all() and not res.fallback.any()
    assert np.all(res.slack == 0)
    _assert_certified(poses, u, res)


@pytest.mark.parametrize("solver", ["exact", DEFAULT_SOLVER])
@settings(max_examples=25)
@given(seed=st.integers(0, 100_000))
def test_decentral_filter_certifies_random_feasible_instances(solver, seed):
    poses, u = _instance(seed)
    assume((_flat(barrier_values(poses, WORLD, PARAMS)) >= 0).all())
    res = make_decentral_filter(solver).filter(poses, u, WORLD)
    assert res.solved.all()
    _assert_certified(poses, u, res)


@settings(max_examples=20)
@given(seed=st.integers(0, 100_000))
def test_backends_agree_on_the_optimum(seed):
    poses, u = _instance(seed)
    assume((_flat(barrier_values(poses, WORLD, PARAMS)) >= 0).all())
    ref = make_central_filter("quadprog", steer=False).filter(poses, u, WORLD).controls
    for solver in ("daqp", "clarabel", "cvxopt"):
        if solver in SOLVERS:
            got = make_central_filter(solver, steer=False).filter(poses, u, WORLD).controls
            np.testing.assert_allclose(got, ref, atol=1e-4)  # interior-point backends stop near 1e-5
    # the centralised optimum is never farther from the proposal than the decentralised answer
    dec = make_decentral_filter(steer=False).filter(poses, u, WORLD).controls
    v = np.clip(u[..., 0], -WORLD.v_max, WORLD.v_max)
    assert np.all(((ref[..., 0] - v) ** 2).sum(-1) <= ((dec[..., 0] - v) ** 2).sum(-1) + 1e-8)


@pytest.mark.parametrize("make", [make_central_filter, make_decentral_filter])
@settings(max_examples=20)
@given(seed=st.integers(0, 100_000))
def test_safe_proposal_passes_through_unchanged(make, seed):
    poses, u = _instance(seed)
    assume((_flat(barrier_values(poses, WORLD, PARAMS)) >= 0).all())
    filt = make()
    once = filt.filter(poses, u, WORLD).controls
    twice = filt.filter(poses, once, WORLD)
    np.testing.assert_array_equal(twice.controls, once)
    assert twice.solved.all()


def test_formation_driving_in_open_space_is_not_touched():
    world = build_world([paper_scenario()])
    u = np.tile([0.6, 0.2], (1, world.n_robots, 1))
    for filt in (make_central_filter(), make_decentral_filter()):
        res = filt.filter(world.start, u, world)
        np.testing.assert_array_equal(res.controls, u)
        assert res.solved.all() and res.active.sum() == 0


def test_blocking_obstacle_is_stopped_exactly_at_the_decay_rate():
    """One robot driving straight at an obstacle: the single active row gives v in closed form."""
    world = build_world([paper_scenario()])
    poses = world.start.copy()
    ox, oy, r = world.obstacles[0, 0]
    gap = 0.2
    poses[0, 0] = [ox - r - world.d_safe - PARAMS.buffer - gap, oy, 0.0]  # facing the obstacle centre
    u = np.zeros((1, world.n_robots, 2))
    u[0, 0, 0] = world.v_max
    for filt in (make_central_filter(steer=False), make_decentral_filter(steer=False)):
        res = filt.filter(poses, u, world)
        assert res.controls[0, 0, 0] == pytest.approx(PARAMS.gamma * gap / world.dt, abs=1e-7)
        assert res.active[0] >= 1 and res.solved.all()


def _inside_margin(heading: float):
    world = build_world([paper_scenario()])
    poses = world.start.copy()
    ox, oy, r = world.obstacles[0, 0]
    poses[0, 0] = [ox + r + world.d_safe + PARAMS.buffer - 0.05, oy, heading]  # 5 cm inside the margin
    u = np.zeros((1, world.n_robots, 2))
    u[0, 0] = [-world.v_max, 0.5]  # proposes to drive into the obstacle
    return world, poses, u


@pytest.mark.parametrize("make", [make_central_filter, make_decentral_filter])
def test_infeasible_instance_reports_the_fallback(make):
    # nearly tangent: even full speed cannot restore h at the decay rate (needs v cos(theta) >= 0.125 m/s)
    world, poses, u = _inside_margin(np.pi / 2 - 0.05)
    res = make().filter(poses, u, world)
    assert not res.solved[0] and res.fallback[0]
    assert res.slack[0] > 0
    rows = central_rows(poses, world, PARAMS)
    viol = row_violation(rows.A, rows.b, res.controls[..., 0])
    braking = row_violation(rows.A, rows.b, np.zeros((1, world.n_robots)))
    assert viol.max() <= braking.max() + 1e-9  # never worse than braking
    # the proposal (backward, deeper in) is refused; the least violation is full speed outward
    assert res.controls[0, 0, 0] == pytest.approx(world.v_max)


@pytest.mark.parametrize("make", [make_central_filter, make_decentral_filter])
def test_violated_state_facing_out_recovers_without_fallback(make):
    world, poses, u = _inside_margin(0.0)  # facing away from the obstacle
    res = make().filter(poses, u, world)
    assert res.solved[0]
    assert res.controls[0, 0, 0] >= PARAMS.gamma * 0.05 / world.dt - 1e-6


def test_steer_only_changes_heading_rates_of_slowed_robots():
    poses, u = _instance(11)
    plain = make_central_filter(steer=False).filter(poses, u, WORLD).controls
    steered = make_central_filter(steer=True).filter(poses, u, WORLD).controls
    np.testing.assert_array_equal(plain[..., 0], steered[..., 0])
    slowed = np.abs(plain[..., 0]) < np.abs(np.clip(u[..., 0], -1.4, 1.4)) - 0.05 * WORLD.v_max
    np.testing.assert_array_equal(plain[..., 1][~slowed], steered[..., 1][~slowed])
    np.testing.assert_array_equal(plain[..., 1], np.clip(u[..., 1], -WORLD.omega_max, WORLD.omega_max))


def test_protocol_and_bad_input():
    filt = make_central_filter()
    assert isinstance(filt, SafetyFilter) and filt.name == "central"
    assert isinstance(make_decentral_filter(), SafetyFilter)
    poses, u = _instance(1)
    with pytest.raises(StateError, match="shape"):
        filt.filter(poses[..., :2], u, WORLD)
    with pytest.raises(StateError, match="shape"):
        filt.filter(poses, u[:, :5], WORLD)
    bad = poses.copy()
    bad[1, 4, 0] = np.nan
    with pytest.raises(StateError, match="robot 4 in environment 1"):
        filt.filter(bad, u, WORLD)


def test_unknown_solver_and_option_are_refused(capsys):
    with pytest.raises(SolverNotFoundError, match="unknown QP solver 'nope'"):
        make_central_filter("nope")
    with pytest.raises(SolverNotFoundError):
        make_decentral_filter("nope")
    with pytest.raises(ConfigError, match="colour"):
        make_central_filter(colour="red")
    with pytest.raises(ConfigError, match="gamma"):
        make_decentral_filter(gamma=2.0)
    from formctl.cli import main

    assert main(["run", "paper", "--filter", "central", "--solver", "nope", "--out", "/tmp/never"]) == 2
    assert "nope" in capsys.readouterr().err


def test_too_small_sensing_radius_is_refused():
    filt = make_decentral_filter(sensing_radius=0.8)
    poses, u = _instance(0)
    with pytest.raises(ConfigError, match="sensing_radius"):
        filt.filter(poses, u, WORLD)


def test_builder_switches_the_filter():
    assert build_pipeline(PipelineSpec(filter="none")).safety_filter is None
    assert build_pipeline(PipelineSpec(filter="central", solver="quadprog")).safety_filter.solver == "quadprog"
    assert build_pipeline(PipelineSpec(filter="decentral")).safety_filter.name == "decentral"


@pytest.mark.parametrize("filt", ["central", "decentral"])
def test_closed_loop_without_projection_keeps_every_barrier_exactly(filt):
    """Nominal plant, no projection: h_{k+1} >= (1 - gamma) h_k at every recorded step."""
    world = build_world([paper_scenario()] + [random_scenario(s) for s in (2, 11)])
    pipe = build_pipeline(PipelineSpec(filter=filt, projection="off"))
    roll = simulate(world, pipe, horizon=120)
    p = roll.poses
    h = np.stack([_flat(barrier_values(p[:, k], world, PARAMS)) for k in range(p.shape[1])], axis=1)
    assert (h >= 0).all()
    assert np.all(h[:, 1:] >= (1 - PARAMS.gamma) * h[:, :-1] - 1e-9)
    assert roll.collisions.sum() == 0 and roll.safety_violations.sum() == 0
    assert roll.filter_fallbacks.sum() == 0


def test_closed_loop_safe_default_has_no_collisions_where_the_unfiltered_law_collides():
    world = build_world([paper_scenario()] + [random_scenario(s) for s in (2, 11)])
    base = simulate(world, build_pipeline(PipelineSpec()), record=False, horizon=250)
    safe = simulate(world, build_pipeline(PipelineSpec(filter="central", projection="safe-state")), record=False,
                    horizon=250)
    assert base.collisions.sum() > 0 and base.safety_violations.sum() > 0
    assert safe.collisions.sum() == 0 and safe.safety_violations.sum() == 0
    assert safe.success[0]  # the paper preset is still solved


def test_filter_runs_in_a_pipeline_with_a_corrector():
    from formctl.correctors import RandomResidual
    from formctl.safety.gate import ResidualGate
    from formctl.safety.projection import SafeKabschProjection

    world = build_world([paper_scenario()])
    pipe = Pipeline(guidance=build_pipeline(PipelineSpec()).guidance, corrector=RandomResidual(1.0, seed=3),
                    gate=ResidualGate(), safety_filter=make_central_filter(), projection=SafeKabschProjection())
    roll = simulate(world, pipe, record=False, horizon=150)
    assert roll.collisions.sum() == 0 and roll.safety_violations.sum() == 0


@pytest.mark.parametrize("make", [make_central_filter, make_decentral_filter])
@settings(max_examples=40)
@given(heading=st.floats(-np.pi, np.pi), depth=st.floats(0.001, 0.2))
@example(heading=1.587890625, depth=0.009765625)  # nearly tangent: found by CI
def test_fallback_is_reported_exactly_when_no_speed_restores_the_margin(make, heading, depth):
    """A robot ``depth`` inside an obstacle margin needs ``dt v cos(theta) >= gamma depth``: the filter
    says "solved" iff some |v| <= v_max does it (closed form), and otherwise falls back, with slack."""
    world = build_world([paper_scenario()])
    poses = world.start.copy()
    ox, oy, r = world.obstacles[0, 0]
    poses[0, 0] = [ox + r + world.d_safe + PARAMS.buffer - depth, oy, heading]  # outward normal is +x
    u = np.zeros((1, world.n_robots, 2))
    res = make().filter(poses, u, world)
    reach = world.dt * world.v_max * abs(np.cos(heading))
    need = PARAMS.gamma * depth
    assume(abs(reach - need) > 1e-6)  # away from the knife edge
    assert bool(res.solved[0]) == (reach > need)
    assert bool(res.fallback[0]) == (reach <= need)
    assert (res.slack[0] > 0) == (reach <= need)
    if reach <= need:  # the best it can do: outward, at full speed unless nearly tangent
        outward = res.controls[0, 0, 0] * np.cos(heading)
        assert outward >= 0.0
        # Nearly tangent (|cos| < 0.1: a = dt cos ~ 1e-3) the relaxation's finite slack penalty
        # trades speed against slack (v* = rho a b / (1 + rho a^2) < v_max); elsewhere it is at the bound.
        if abs(np.cos(heading)) > 0.1:
            assert outward == pytest.approx(world.v_max * abs(np.cos(heading)))


def test_filtered_rollouts_are_seeded_deterministic():
    world = build_world([paper_scenario(), random_scenario(2)])
    pipe = build_pipeline(PipelineSpec(filter="central", projection="safe-state", noise=True))
    a = simulate(world, pipe, rng=[np.random.default_rng(s) for s in (1, 2)], horizon=60)
    b = simulate(world, pipe, rng=[np.random.default_rng(s) for s in (1, 2)], horizon=60)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.controls, b.controls)


@given(st.integers(0, 10_000), st.integers(1, 12), st.integers(0, 30))
def test_direct_daqp_call_equals_the_qpsolvers_wrapper(seed, n, m):
    from qpsolvers import Problem, solve_problem

    from formctl.safety.solvers import solve_qp

    rng = np.random.default_rng(seed)
    q = rng.normal(size=n)
    G = rng.normal(size=(m, n))
    h = rng.normal(size=m) + 0.5
    lb, ub = np.full(n, -1.4), np.full(n, 1.4)
    ours = solve_qp("daqp", np.eye(n), q, G if m else None, h if m else None, lb, ub)
    ref = solve_problem(Problem(np.eye(n), q, G if m else None, h if m else None, lb=lb, ub=ub), solver="daqp")
    assert ours.found == bool(ref.found)
    if ours.found:
        np.testing.assert_array_equal(ours.x, ref.x)


@settings(max_examples=20)
@given(seed=st.integers(0, 2**31), spread=st.sampled_from([0.15, 0.3, 0.6]))
def test_batched_filter_equals_daqp(seed, spread):
    """``solver="batched"`` (compiled dual active set, all environments in one pass) gives DAQP's
    answer: same controls (1e-9), solved flags and active rows, and is certified."""
    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(7)])
    rng = np.random.default_rng(seed)
    poses = world.start.copy()
    poses[..., :2] += rng.normal(0.0, spread, poses.shape[:2] + (2,))
    poses[..., 2] = rng.uniform(-np.pi, np.pi, poses.shape[:2])
    u = rng.uniform(-1.0, 1.0, poses.shape[:2] + (2,)) * world.bounds
    ref = make_central_filter("daqp").filter(poses, u, world)
    got = make_central_filter("batched").filter(poses, u, world)
    assert (got.solved == ref.solved).all()
    ok = ref.solved
    np.testing.assert_allclose(got.controls[ok], ref.controls[ok], rtol=0, atol=1e-9)
    assert (got.active[ok] == ref.active[ok]).all()
    if ok.all() and (_flat(barrier_values(poses, world, PARAMS)) >= 0).all():
        _assert_certified(poses, u, got, world)


def test_projection_qp_matches_daqp_and_detects_infeasibility():
    """The compiled projection QP behind ``batched``, through `solve_qp`: DAQP's optimum on random
    feasible problems (dependent rows included), "not found" on infeasible ones."""
    from formctl.safety.solvers import solve_qp

    rng = np.random.default_rng(5)
    for trial in range(200):
        n, r = int(rng.integers(1, 9)), int(rng.integers(0, 12))
        G = rng.normal(size=(r, n))
        if r > 2:
            G[-1] = 2.0 * G[0]  # a parallel row
        x0 = rng.uniform(-0.5, 0.5, n)  # feasible point inside the box
        h = G @ x0 + rng.uniform(0.0, 0.3, r)
        q = rng.normal(size=n) * 2
        lb, ub = -np.ones(n), np.ones(n)
        a = solve_qp("daqp", np.eye(n), q, G, h, lb, ub)
        b = solve_qp("batched", np.eye(n), q, G, h, lb, ub)
        assert a.found and b.found, trial
        np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-9)
    bad = solve_qp("batched", np.eye(2), np.zeros(2), np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-0.5, -0.5]),
                   -np.ones(2), np.ones(2))
    assert not bad.found


def _qp_kernel_answers(kernel, poses, u, world, params):
    from formctl.safety.cbf_qp import _kernel_constants, _row_count
    from formctl.safety.fallback import TOL

    bsz, n = poses.shape[:2]
    v = np.clip(u[..., 0], -world.v_max, world.v_max)
    out, status, active = np.empty((bsz, n)), np.empty(bsz, dtype=np.int64), np.empty(bsz, dtype=np.int64)
    obs, group, counts, ws = _kernel_constants(world, params)
    p = params
    kernel(np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]), np.ascontiguousarray(poses[..., 2]),
           v, obs, group, counts, ws, float(world.dt), p.gamma, world.d_min + p.buffer, world.d_safe + p.buffer,
           world.d_group + p.buffer, float(world.robot_radius), p.workspace, float(world.v_max), TOL,
           _row_count(world, p), out, status, active)
    return out, status, active


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), spread=st.sampled_from([0.05, 0.3, 1.0, 3.0]),
       params=st.sampled_from([PARAMS, BarrierParams(gamma=1.0, buffer=0.0), BarrierParams(gamma=0.1, workspace=False)]),
       edge=st.booleans())
def test_culled_batched_kernel_equals_the_dense_one_bit_for_bit(seed, spread, params, edge):
    """`central_qp_kernel` forms only the rows the speed box does not imply; its speeds, statuses and
    active counts equal those of the dense reference that forms every row, bit for bit, also with
    robots placed exactly on the culling distance (``edge``) and proposals at the speed bound (the
    kernel clips nothing: it is given clipped proposals, as the filter gives it)."""
    from formctl.safety._qp_kernels import central_qp_kernel
    from formctl.safety._qp_reference import central_qp_dense_kernel

    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(7)])
    rng = np.random.default_rng(seed)
    poses = world.start.copy()
    poses[..., :2] += rng.normal(0.0, spread, poses.shape[:2] + (2,))
    poses[..., 2] = rng.uniform(-np.pi, np.pi, poses.shape[:2])
    u = rng.choice([-1.5, -1.0, -0.3, 0.0, 0.5, 1.0, 1.5], poses.shape[:2] + (2,)) * world.bounds
    if edge:  # robots facing a neighbour, an obstacle and a wall at full speed from the culling distance
        move = world.dt * world.v_max / params.gamma
        ang = rng.uniform(-np.pi, np.pi, world.batch)
        rel = rng.choice([-1e-9, 0.0, 1e-9, 2e-9], (3, world.batch))
        dist = world.d_min + params.buffer + 2.0 * move * (1.0 + rel[0])
        poses[:, 1, :2] = poses[:, 0, :2] + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
        poses[:, 0, 2], poses[:, 1, 2] = ang, ang + np.pi
        ob = world.obstacles[:, 0]
        reach = ob[:, 2] + world.d_safe + params.buffer + move * (1.0 + rel[1])
        poses[:, 2, :2] = ob[:, :2] + reach[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
        poses[:, 2, 2] = ang + np.pi
        poses[:, 3, 0] = world.workspace[0] + world.robot_radius + move * (1.0 + rel[2])
        poses[:, 3, 2] = np.pi
        u[:, :4, 0] = world.v_max
    (out, status, active), (out_d, status_d, active_d) = (
        _qp_kernel_answers(k, poses, u, world, params) for k in (central_qp_kernel, central_qp_dense_kernel))
    np.testing.assert_array_equal(status, status_d)
    np.testing.assert_array_equal(active, active_d)
    ok = status < 2  # the speeds of a failed environment are left to the caller's fallback
    np.testing.assert_array_equal(out[ok], out_d[ok])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 12), r=st.integers(0, 20), scale=st.sampled_from([1e-3, 1.0, 10.0]))
def test_projection_qp_equals_its_dense_form_bit_for_bit(seed, n, r, scale):
    """`project_box_rows` scores a box constraint from its one non-zero; the dense form (every normal a
    full vector) gives the same flag and point, bit for bit, also with zero and parallel rows."""
    from formctl.safety._qp_kernels import project_box_rows
    from formctl.safety._qp_reference import project_box_rows_dense

    rng = np.random.default_rng(seed)
    C = rng.normal(size=(r, n)) * scale
    if r > 2:
        C[-1] = 2.0 * C[0]  # a parallel row
    if r > 1 and seed % 3 == 0:
        C[1] = 0.0  # a zero row
    d = rng.normal(size=r) * rng.choice([0.01, 0.3, 3.0])
    v = rng.normal(size=n) * 2.0
    lo, hi = np.full(n, -1.4), np.full(n, 1.4)
    x, x_d = np.empty(n), np.empty(n)
    found = project_box_rows(v, C, d, r, lo, hi, x)
    assert found == project_box_rows_dense(v, C, d, r, lo, hi, x_d)
    if found:
        np.testing.assert_array_equal(x, x_d)


NOISE_ROWS = __import__("pathlib").Path(__file__).parent / "data" / "projection_noise_rows.npz"


def test_projection_qp_ignores_rows_whose_normal_is_rounding_noise():
    # Recorded from a 64-robot grid crossing (block filter, solver="batched"): a formation-pair row
    # whose gradient cancels to ~1e-16 in the block; normalised, it became a real constraint and
    # the projection method gave up where DAQP solved (623 fallback steps in that episode).
    from formctl.safety._qp_kernels import project_box_rows
    from formctl.safety.solvers import _solve_daqp

    data = np.load(NOISE_ROWS)
    for i in range(3):
        q, G, h, lb, ub = (data[f"{k}{i}"] for k in ("q", "G", "h", "lb", "ub"))
        assert ((np.abs(G) > 0) & (np.abs(G) < 1e-12)).any()  # a noise entry, as recorded
        x = np.empty(q.size)
        assert project_box_rows(-q, -G, -h, G.shape[0], lb, ub, x)
        assert (G @ x - h).max() <= 1e-12 and (x >= lb - 1e-12).all() and (x <= ub + 1e-12).all()
        ref = _solve_daqp(np.eye(q.size), q, G, h, lb, ub)
        assert 0.5 * x @ x + q @ x == pytest.approx(0.5 * ref.x @ ref.x + q @ ref.x, abs=1e-9)


def test_batched_solver_falls_back_to_daqp_when_the_projection_gives_up(monkeypatch):
    import formctl.safety.solvers as solvers

    q, G, h = np.array([-1.0, -1.0]), np.array([[1.0, 1.0]]), np.array([1.0])
    lb, ub = np.full(2, -2.0), np.full(2, 2.0)
    good = solvers.solve_qp("batched", np.eye(2), q, G, h, lb, ub)
    monkeypatch.setattr(solvers, "_solve_projection",
                        lambda *a: solvers.QpResult(x=None, found=False, seconds=0.0))
    again = solvers.solve_qp("batched", np.eye(2), q, G, h, lb, ub)
    assert good.found and again.found
    np.testing.assert_allclose(again.x, good.x, atol=1e-9)
    np.testing.assert_allclose(good.x, [0.5, 0.5], atol=1e-12)
