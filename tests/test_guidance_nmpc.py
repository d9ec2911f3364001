"""NMPC guidance: constraints, fatrop = IPOPT, warm start, budget and fallback chain, determinism, options."""

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formctl.builder import PipelineSpec, build_pipeline
from formctl.errors import ConfigError
from formctl.generators import paper_scenario, random_scenario
from formctl.guidance.nmpc import NmpcGuidance, joint_rollout
from formctl.guidance.nmpc_body import BodyNmpc, NmpcGains
from formctl.guidance.paths import points_along
from formctl.guidance.virtual_structure import VirtualStructureGains, VirtualStructureGuidance
from formctl.kabsch import centroids, kabsch_align
from formctl.pipeline import Guidance, Pipeline
from formctl.registry import resolve
from formctl.simulator import simulate
from formctl.world import build_world

H = NmpcGains().horizon
REF = np.column_stack([0.3 * np.arange(1, H + 1), np.zeros(H)])  # runs at 1.5 m/s, through x = 2
BOX = np.array([-10.0, 10.0, -10.0, 10.0])
FAR = np.array([[1e3, 1e3, 0.0]])
INSTANCES = Path(__file__).parent / "data" / "nmpc_instances.npz"


def solve(prob, obs, box=BOX, ref=REF, others=None):
    others = np.full((prob.n_oth, H, 2), 1e3) if others is None else others
    p = prob.params(np.zeros(4), ref, obs, others, box, 2.65)
    sol = prob.solve(p)
    assert sol["success"], sol["status"]
    return sol, prob.predict(np.zeros(4), sol["u"])


def test_registry_and_protocol():
    g = resolve("guidance", "nmpc")
    assert isinstance(g, NmpcGuidance) and isinstance(g, Guidance)
    assert g.gains.solver == "fatrop"


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_obstacle_and_speed_bounds_hold_where_the_unconstrained_optimum_violates_them(solver):
    g = NmpcGains(solver=solver)
    sol_free, z_free = solve(BodyNmpc(g, 1, 0, 0.2), FAR)
    obs = np.array([[2.0, 0.05, 1.0]])
    assert (np.linalg.norm(z_free[1:] - obs[0, :2], axis=1) < obs[0, 2]).any()  # straight through
    sol, z = solve(BodyNmpc(g, 1, 0, 0.2), obs)
    assert np.linalg.norm(z[1:] - obs[0, :2], axis=1).min() >= obs[0, 2] - 1e-5
    assert np.linalg.norm(sol["u"], axis=1).max() <= g.v_body + 1e-6
    assert np.isclose(np.linalg.norm(sol_free["u"], axis=1).max(), g.v_body, atol=1e-4)  # the bound is active


def test_workspace_constraint_holds():
    prob = BodyNmpc(NmpcGains(), 0, 0, 0.2)
    ref = np.column_stack([0.2 * np.arange(1, H + 1), 0.2 * np.arange(1, H + 1)])
    _, z = solve(prob, np.zeros((0, 3)), box=np.array([-10.0, 10.0, -10.0, 0.5]), ref=ref)
    assert z[:, 1].max() <= 0.5 + 1e-5
    _, z_free = solve(prob, np.zeros((0, 3)), ref=ref)
    assert z_free[:, 1].max() > 1.0


def test_separation_is_kept_from_another_formations_plan():
    prob = BodyNmpc(NmpcGains(), 0, 1, 0.2)
    other = np.tile([[3.0, 0.0]], (H, 1))[None]  # parked on the reference line
    _, z = solve(prob, np.zeros((0, 3)), others=other)
    assert np.linalg.norm(z[1:] - [3.0, 0.0], axis=1).min() >= 2.65 - 1e-3


def test_fatrop_equals_ipopt_on_recorded_instances():
    """Instances recorded from the closed loop on the paper preset by ``bench_nmpc.py --record``."""
    data = np.load(INSTANCES)
    dt = float(data["dt"])
    assert len(data["sizes"]) >= 4
    tight = NmpcGuidance(NmpcGains(tol=1e-6))
    for i, (n_obs, n_oth) in enumerate(data["sizes"]):
        fat = tight.problem(int(n_obs), int(n_oth), dt)
        ipo = tight.problem(int(n_obs), int(n_oth), dt, "ipopt")
        a, b = fat.solve(data[f"p{i}"]), ipo.solve(data[f"p{i}"])
        assert a["success"] and b["success"]
        np.testing.assert_allclose(a["u"], b["u"], atol=5e-4)  # both at tol 1e-6 on the KKT conditions
        # ... and the recorded plans (default tol 1e-4) are the same optimum
        np.testing.assert_allclose(b["u"], data[f"u_ipopt{i}"], atol=1e-2)
        np.testing.assert_allclose(a["u"], data[f"u_fatrop{i}"], atol=1e-2)


def test_warm_start_reaches_the_cold_optimum_and_shift_keeps_the_dynamics():
    prob = BodyNmpc(NmpcGains(), 1, 0, 0.2)
    obs = np.array([[2.0, 0.6, 0.8]])
    cold, _ = solve(prob, obs)
    p = prob.params(np.zeros(4), REF, obs, np.zeros((0, H, 2)), BOX, 2.65)
    warm = prob.solve(p, cold["x"], cold["lam_g"])
    assert warm["success"]
    np.testing.assert_allclose(warm["u"], cold["u"], atol=1e-4)
    x = prob.shift(cold["x"]).reshape(-1)
    assert x.shape == cold["x"].shape
    pos = np.array([x[k * prob.stride : k * prob.stride + 2] for k in range(H + 1)])
    u = np.array([x[k * prob.stride + 4 : k * prob.stride + 6] for k in range(H)])
    np.testing.assert_allclose(pos[1:], pos[:-1] + 0.2 * u, atol=1e-6)  # gap-free guess
    assert prob.shift_duals(cold["lam_g"]).shape == cold["lam_g"].shape


def test_points_along_interpolates_and_clamps():
    paths = np.array([[[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]]])
    arc = np.array([[[0.0, 2.0, 4.0]]])
    pts = points_along(paths, arc, np.array([[[1.0, 3.0, 9.0]]]))
    np.testing.assert_allclose(pts, [[[[1.0, 0.0], [2.0, 1.0], [2.0, 2.0]]]])


def test_joint_rollout_starts_with_the_virtual_structure_body_command():
    world = build_world(paper_scenario())
    ref = VirtualStructureGains(max_body_speed=1.0)
    vs = VirtualStructureGuidance(ref)
    state = vs.reset(world, world.start)
    fit = kabsch_align(world.start, world.formations)
    v, _, _ = vs.body_command(fit, world.start, world, state)
    pts, first = joint_rollout(fit.centroid, state.paths, state.arclength, state.progress, world, ref, H)
    np.testing.assert_allclose(first, v, atol=1e-12)
    np.testing.assert_allclose(pts[:, :, 0], fit.centroid + world.dt * v, atol=1e-12)
    assert pts.shape == (1, 3, H, 2)


def test_zero_budget_falls_back_to_the_shifted_plan_then_the_virtual_structure():
    world = build_world(paper_scenario())
    zero = NmpcGuidance(NmpcGains(step_budget=0.0))
    # No plan yet: the virtual-structure command, exactly.
    s0 = zero.reset(world, world.start)
    u, s1 = zero.command(world.start, world, s0)
    vs = VirtualStructureGuidance(VirtualStructureGains(max_body_speed=1.0))
    u_vs, _ = vs.command(world.start, world, vs.reset(world, world.start))
    np.testing.assert_allclose(u, u_vs, atol=1e-12)
    assert s1.skipped == 3 and s1.fallbacks.tolist() == [0, 3] and not s1.solve_times
    # With a plan: its shifted inputs, as long as it lasts; then the virtual structure again.
    good = NmpcGuidance()
    _, s = good.command(world.start, world, good.reset(world, world.start))
    plan = s.plans.copy()
    for k in range(1, H + 1):
        u, s = zero.command(world.start, world, s)
        assert np.abs(u[..., 0]).max() <= world.v_max and np.abs(u[..., 1]).max() <= world.omega_max
        if k < H:
            np.testing.assert_allclose(s.velocity, plan[:, :, k])
    assert s.fallbacks.tolist() == [3 * (H - 1), 3]
    # max_iter = 0 builds no solver and falls back the same way.
    none = NmpcGuidance(NmpcGains(max_iter=0))
    u0, _ = none.command(world.start, world, none.reset(world, world.start))
    np.testing.assert_allclose(u0, u_vs, atol=1e-12)
    assert not none._problems


def test_determinism_with_seeds():
    world = build_world(random_scenario(3))
    spec = PipelineSpec(guidance="nmpc", filter="central", projection="safe-state", noise=True)
    runs = [simulate(world, build_pipeline(spec), horizon=25, rng=[np.random.default_rng(7)]) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].poses, runs[1].poses)


@pytest.mark.parametrize(
    "opts, field",
    [({"solver": "qpoases"}, "solver"), ({"horizon": 1}, "horizon"), ({"max_iter": -1}, "max_iter"),
     ({"step_budget": -0.1}, "step_budget"), ({"q": float("nan")}, "q"), ({"v_body": 0.0}, "v_body"),
     ({"max_neighbours": 2.5}, "max_neighbours"), ({"reference": 3}, "reference"), ({"solve_every": 0}, "solve_every"),
     ({"solve_every": 15}, "solve_every")],
)
def test_bad_options_raise_config_error_naming_the_field(opts, field):
    with pytest.raises(ConfigError, match=rf"NmpcGains\.{field}\b"):
        NmpcGains(**opts)


def test_bad_gains_object_is_refused():
    with pytest.raises(ConfigError, match="gains"):
        NmpcGuidance(gains={"horizon": 10})


def test_closed_loop_makes_progress_without_collisions():
    world = build_world(paper_scenario())
    guidance = NmpcGuidance()
    roll = simulate(world, Pipeline(guidance=guidance), horizon=40)
    c = centroids(roll.poses[0], world.formations)
    d0 = np.linalg.norm(c[0] - world.goals[0], axis=-1)
    d1 = np.linalg.norm(c[-1] - world.goals[0], axis=-1)
    assert (d0 - d1 > 4.0).all() and roll.collisions[0] == 0
    assert roll.formation_error[0] < 0.02


@pytest.mark.slow
def test_paper_preset_reaches_goals():
    world = build_world(paper_scenario())
    roll = simulate(world, Pipeline(guidance=NmpcGuidance()), record=False)
    assert roll.success[0] and roll.collisions[0] == 0


@pytest.mark.slow
def test_ring_of_eight_with_antipodal_goals_reaches_goals():
    from formctl.scenario import FormationSpec, ObstacleSpec, ScenarioConfig

    ang = 2 * np.pi * np.arange(8) / 8 + 0.3
    forms = tuple(FormationSpec(start=(8 * np.cos(a), 8 * np.sin(a)), goal=(-8 * np.cos(a), -8 * np.sin(a)),
                                shape=("triangle", "square", "x")[k % 3]) for k, a in enumerate(ang))
    obs = tuple(ObstacleSpec(center=(3.6 * np.cos(a), 3.6 * np.sin(a)), radius=0.7)
                for a in 0.3 + np.pi / 8 + 2 * np.pi * np.arange(6) / 6)
    world = build_world(ScenarioConfig(formations=forms, obstacles=obs))
    roll = simulate(world, Pipeline(guidance=NmpcGuidance()), record=False)
    assert roll.success[0] and roll.collisions[0] == 0


def test_deadlock_rule_orbits_in_a_shared_sense_then_the_lower_priority_backs_off():
    from formctl.scenario import FormationSpec, ScenarioConfig

    # Head on: 0 goes right, 1 goes left, both at rest 2.7 m apart on the line y = 0.
    cfg = ScenarioConfig(formations=(FormationSpec(start=(-6.0, 0.0), goal=(6.0, 0.0), shape="square"),
                                     FormationSpec(start=(6.0, 0.0), goal=(-6.0, 0.0), shape="square")))
    world = build_world(cfg)
    guidance = NmpcGuidance()
    state = guidance.reset(world, world.start)
    c = np.array([[[-1.35, 0.1], [1.35, -0.1]]])
    g = guidance.gains
    state.progress[:] = 4.65
    state.stall[:] = g.stall_steps - 1
    stall, orbit = guidance._deadlock_rule(c, world, state)
    assert (orbit[0, :, 0] == g.unstick_steps).all() and (stall == 0).all()
    v = orbit[0, :, 1:3]
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), g.unstick_speed)
    u = (c[0, 0] - c[0, 1]) / np.linalg.norm(c[0, 0] - c[0, 1])
    assert abs(v[0] @ u) < 1e-9 and np.allclose(v[0], -v[1])  # tangential, one rotation sense for the pair
    # Stalled again, twice: the other sense, then formation 1 (lower priority) backs off along its path.
    state.orbit = orbit
    for tries in (2, 3):
        state.orbit[..., 0] = 0
        state.stall[:] = g.stall_steps - 1
        stall, nxt = guidance._deadlock_rule(c, world, state)
        assert (nxt[0, :, 4] == tries).all()
        if tries == 2:
            np.testing.assert_allclose(nxt[0, :, 1:3], -v)
        state.orbit = nxt
    assert np.isnan(nxt[0, 0, 5]) and np.isfinite(nxt[0, 1, 5])
    assert nxt[0, 1, 5] > c[0, 1, 0] and nxt[0, 1, 7] == 0  # back toward its start, yielding to 0


def test_deadlock_rule_in_a_crowd_backs_off_every_body_but_the_highest_priority_one_at_once():
    from formctl.scenario import FormationSpec, ScenarioConfig

    # Three squares bound across a common centre, stalled there on the first try.
    ang = np.pi / 2 + 2 * np.pi * np.arange(3) / 3
    forms = tuple(FormationSpec(start=(7 * np.cos(a), 7 * np.sin(a)), goal=(-7 * np.cos(a), -7 * np.sin(a)),
                                shape="square") for a in ang)
    world = build_world(ScenarioConfig(formations=forms))
    guidance = NmpcGuidance()
    state = guidance.reset(world, world.start)
    g = guidance.gains
    c = 1.6 * np.stack([np.cos(ang), np.sin(ang)], -1)[None]  # 2.77 m apart: all three near each other
    state.progress[:] = 5.4
    state.stall[:] = g.stall_steps - 1
    _, orbit = guidance._deadlock_rule(c, world, state)
    assert (orbit[0, :, 4] == 1).all()  # first stall of each
    assert np.isnan(orbit[0, 0, 5]) and np.linalg.norm(orbit[0, 0, 1:3]) == pytest.approx(g.unstick_speed)
    assert np.isfinite(orbit[0, 1:, 5]).all() and (orbit[0, 1:, 1:3] == 0).all()  # 1 and 2 back off ...
    assert orbit[0, 1, 7] == 0 and orbit[0, 2, 7] in (0, 1)  # ... from a higher-priority neighbour
    back = orbit[0, 1:, 5:7]
    assert (np.linalg.norm(back, axis=1) > np.linalg.norm(c[0, 1:], axis=1)).all()  # outward, along their paths


def test_move_blocking_solves_less_and_still_progresses_safely():
    """``solve_every = 3``: about a third of the solves, every formation still approaches its goal, no contact."""
    world = build_world(paper_scenario())
    start = centroids(world.start, world.formations)[0]
    solves = []
    for gains in (NmpcGains(), NmpcGains(solve_every=3)):
        pipe = Pipeline(guidance=NmpcGuidance(gains))
        poses, state = world.start, pipe.reset(world, world.start)
        for _ in range(24):
            res = pipe.step(poses, world, state)
            poses, state = res.poses, res.guidance_state
        solves.append(len(state.solve_times))
        c = centroids(poses, world.formations)[0]
        assert np.all(np.linalg.norm(c - world.goals[0], axis=-1) < np.linalg.norm(start - world.goals[0], axis=-1))
    assert solves[1] <= 0.5 * solves[0]


@settings(max_examples=30, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(-np.pi, np.pi),
       st.floats(0.05, 1.3), st.floats(0.0, 0.1), st.integers(0, 2), st.integers(0, 1), st.integers(0, 2**31))
def test_closed_form_is_the_global_optimum_where_no_constraint_binds(x, y, vx, vy, heading, speed, wiggle, n_obs,
                                                                     n_oth, seed):
    g = NmpcGains(tol=1e-9)
    prob, nlp_solver = _problems(g, n_obs, n_oth)
    rng = np.random.default_rng(seed)
    z0 = np.array([x, y, vx, vy])
    d = np.array([np.cos(heading), np.sin(heading)])
    ref = z0[:2] + np.outer(0.2 * speed * np.arange(1, H + 1), d) + wiggle * np.sin(np.arange(H))[:, None]
    obs = np.column_stack([z0[:2] + rng.uniform(-4, 4, (n_obs, 2)), rng.uniform(0.3, 1.2, n_obs)])
    others = z0[:2] + rng.uniform(-6, 6, (n_oth, 1, 2)) + np.linspace(0, 1, H)[None, :, None] * rng.normal(size=(n_oth, 1, 2))
    p = prob.params(z0, ref, obs, others, BOX, 2.65)
    free, nlp = prob.solve_free(p), nlp_solver.solve(p)
    if free is None:
        return
    pos = prob.predict(z0, free["u"])[1:]  # feasible by construction ...
    assert (np.linalg.norm(free["u"], axis=1) < g.v_body).all()
    assert (np.linalg.norm(pos[:, None] - obs[None, :, :2], axis=-1) >= obs[None, :, 2]).all()
    assert (np.linalg.norm(pos[None] - others, axis=-1) >= 2.65).all()
    # ... and no plan of the NLP tracks better (its slacks may dip below zero within the solver's
    # tolerance, so its own cost is compared without them): the relaxation's minimiser is the global one.
    assert nlp["success"] and _tracking_cost(g, z0, ref, nlp["u"]) >= free["cost"] - 1e-12
    assert free["cost"] == pytest.approx(_tracking_cost(g, z0, ref, free["u"]), rel=1e-12)
    if n_obs + n_oth == 0:  # convex: the solver finds the same point
        np.testing.assert_allclose(free["u"], nlp["u"], atol=1e-6)
        np.testing.assert_allclose(free["x"], nlp["x"], atol=1e-6)  # the same decision vector layout


def _tracking_cost(g, z0, ref, u):
    pos = z0[:2] + 0.2 * np.cumsum(u, axis=0)
    w = np.full(H, g.q)
    w[-1] = g.q_terminal
    prev = np.vstack([z0[2:], u[:-1]])
    return float((w * ((pos - ref) ** 2).sum(1)).sum() + g.r_v * (u**2).sum() + g.r_d * ((u - prev) ** 2).sum())


@lru_cache(maxsize=8)
def _problems(g, n_obs, n_oth):
    return BodyNmpc(g, n_obs, n_oth, 0.2), BodyNmpc(g, n_obs, n_oth, 0.2, "ipopt")


def test_closed_form_declines_active_bounds_and_other_rows():
    prob = BodyNmpc(NmpcGains(), 0, 0, 0.2)
    fast = np.column_stack([0.3 * np.arange(1, H + 1), np.zeros(H)])  # 1.5 m/s > v_body
    slow = fast / 3
    p = prob.params(np.zeros(4), slow, np.zeros((0, 3)), np.zeros((0, H, 2)), BOX, 2.65)
    assert prob.solve_free(p) is not None
    p = prob.params(np.zeros(4), fast, np.zeros((0, 3)), np.zeros((0, H, 2)), BOX, 2.65)
    assert prob.solve_free(p) is None
    p = prob.params(np.zeros(4), slow, np.zeros((0, 3)), np.zeros((0, H, 2)), np.array([-10, 0.5, -10, 10.0]), 2.65)
    assert prob.solve_free(p) is None  # the plan would leave the box
    # Rows that do not bind leave the free optimum (the relaxation's minimiser is feasible)...
    one = BodyNmpc(NmpcGains(tol=1e-9), 1, 1, 0.2, "ipopt")
    parked_far = np.full((1, H, 2), 50.0)
    p = one.params(np.zeros(4), slow, FAR, parked_far, BOX, 2.65)
    free = one.solve_free(p)
    np.testing.assert_allclose(free["u"], prob.solve_free(prob.params(np.zeros(4), slow, np.zeros((0, 3)),
                                                                       np.zeros((0, H, 2)), BOX, 2.65))["u"])
    np.testing.assert_allclose(free["u"], one.solve(p)["u"], atol=1e-6)
    assert free["x"].shape == (one.nx,)
    # ... one that binds sends the problem to the solver.
    on_path = np.array([[0.5, 0.0, 0.3]])
    assert one.solve_free(one.params(np.zeros(4), slow, on_path, parked_far, BOX, 2.65)) is None
    in_the_way = np.tile([[1.0, 0.5]], (H, 1))[None]
    assert one.solve_free(one.params(np.zeros(4), slow, FAR, in_the_way, BOX, 2.65)) is None


@pytest.mark.parametrize("n_obs, n_oth", [(0, 0), (1, 1), (2, 0)])
def test_closed_form_multipliers_are_the_solvers(n_obs, n_oth):
    # A later solve warm-starts from a closed-form plan with these, as from a solved one.
    prob = BodyNmpc(NmpcGains(tol=1e-10), n_obs, n_oth, 0.2, "ipopt")
    z0 = np.array([0.0, 0.0, 0.2, -0.1])
    ref = np.outer(0.12 * np.arange(1, H + 1), [1.0, 0.3])
    p = prob.params(z0, ref, np.tile([5.0, 5.0, 0.5], (n_obs, 1)), np.full((n_oth, H, 2), 30.0), BOX, 2.65)
    free, nlp = prob.solve_free(p), prob.solve(p)
    assert free is not None and nlp["success"]
    np.testing.assert_allclose(free["lam_g"], nlp["lam_g"], atol=1e-4)  # IPOPT's barrier on the slack bounds
    assert np.abs(nlp["lam_g"]).max() > 0.1  # not trivially zero


@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.1, 1.0))
def test_path_edge_is_the_distance_from_the_polyline_to_the_obstacle_edge(ox, oy, r):
    from formctl.guidance.nmpc import _path_edge

    path = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [4.0, 3.0]])  # padded with the goal, as planned
    dense = np.concatenate([np.linspace(path[0], path[1], 4001), np.linspace(path[1], path[2], 3001)])
    expected = np.linalg.norm(dense - [ox, oy], axis=1).min() - r
    got = _path_edge(path[None, None], np.array([[[ox, oy, r]]]))[0, 0, 0]
    assert got == pytest.approx(expected, abs=2e-3) and got <= expected + 1e-12
