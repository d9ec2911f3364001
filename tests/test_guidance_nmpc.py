"""NMPC guidance: constraints hold where the unconstrained optimum breaks them; warm start; fallback."""

import numpy as np
import pytest

from formctl.generators import paper_scenario
from formctl.guidance.nmpc import BodyNmpc, NmpcGains, NmpcGuidance, points_along
from formctl.kabsch import centroids
from formctl.pipeline import Guidance, Pipeline
from formctl.registry import resolve
from formctl.simulator import simulate
from formctl.world import build_world

H = NmpcGains().horizon
REF = np.column_stack([0.3 * np.arange(1, H + 1), np.zeros(H)])  # runs at 1.5 m/s, through x = 2
BOX = np.array([-10.0, 10.0, -10.0, 10.0])


def solve(prob, obs, box=BOX, ref=REF, others=None):
    others = np.zeros((prob.n_oth, H, 2)) if others is None else others
    p = prob.params(np.zeros(3), ref, obs, others, box, np.zeros(2), 2.65)
    sol = prob.solve(p)
    assert sol["success"], sol["status"]
    return sol, prob.predict(np.zeros(3), sol["u"])


def test_registry_and_protocol():
    g = resolve("guidance", "nmpc")
    assert isinstance(g, NmpcGuidance) and isinstance(g, Guidance)


def test_obstacle_and_input_bounds_hold_where_the_unconstrained_optimum_violates_them():
    g = NmpcGains()
    free = BodyNmpc(g, 0, 0, 0.2)
    sol_free, z_free = solve(free, np.zeros((0, 3)))
    obs = np.array([[2.0, 0.05, 1.0]])
    assert (np.linalg.norm(z_free[1:, :2] - obs[0, :2], axis=1) < obs[0, 2]).any()  # straight through
    prob = BodyNmpc(g, 1, 0, 0.2)
    sol, z = solve(prob, obs)
    assert np.linalg.norm(z[1:, :2] - obs[0, :2], axis=1).min() >= obs[0, 2] - 1e-6
    assert sol["x"][2 * H :].max() < 1e-6  # obstacle slack unused
    u = sol["u"]
    assert u[:, 0].max() <= g.v_body + 1e-9 and u[:, 0].min() >= -g.v_reverse - 1e-9
    assert np.abs(u[:, 1]).max() <= g.omega_body + 1e-9
    assert np.isclose(sol_free["u"][:, 0].max(), g.v_body, atol=1e-6)  # the speed bound is active


def test_workspace_constraint_holds():
    prob = BodyNmpc(NmpcGains(), 0, 0, 0.2)
    ref = np.column_stack([0.2 * np.arange(1, H + 1), 0.2 * np.arange(1, H + 1)])
    box = np.array([-10.0, 10.0, -10.0, 0.5])
    _, z = solve(prob, np.zeros((0, 3)), box=box, ref=ref)
    assert z[:, 1].max() <= 0.5 + 1e-6
    _, z_free = solve(prob, np.zeros((0, 3)), ref=ref)
    assert z_free[:, 1].max() > 1.0


def test_separation_is_kept_from_another_formations_plan():
    prob = BodyNmpc(NmpcGains(), 0, 1, 0.2)
    other = np.tile([[3.0, 0.0]], (H, 1))[None]  # parked on the reference line
    _, z = solve(prob, np.zeros((0, 3)), others=other)
    assert np.linalg.norm(z[1:, :2] - [3.0, 0.0], axis=1).min() >= 2.65 - 1e-3


def test_warm_start_reaches_the_cold_optimum():
    prob = BodyNmpc(NmpcGains(), 1, 0, 0.2)
    obs = np.array([[2.0, 0.6, 0.8]])
    cold, _ = solve(prob, obs)
    p = prob.params(np.zeros(3), REF, obs, np.zeros((0, H, 2)), BOX, np.zeros(2), 2.65)
    warm = prob.solve(p, cold["x"], cold["lam_x"], cold["lam_g"])
    assert warm["success"]
    np.testing.assert_allclose(warm["u"], cold["u"], atol=1e-4)


def test_points_along_interpolates_and_clamps():
    paths = np.array([[[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]]])
    arc = np.array([[[0.0, 2.0, 4.0]]])
    pts = points_along(paths, arc, np.array([[[1.0, 3.0, 9.0]]]))
    np.testing.assert_allclose(pts, [[[[1.0, 0.0], [2.0, 1.0], [2.0, 2.0]]]])


def test_failed_solve_falls_back_to_shifted_plan_then_brakes():
    world = build_world(paper_scenario())
    good = NmpcGuidance()
    state = good.reset(world, world.start)
    _, state = good.command(world.start, world, state)
    plan = state.plans.copy()
    bad = NmpcGuidance(gains=NmpcGains(max_iter=0))
    _, s1 = bad.command(world.start, world, state)
    assert s1.failures == world.formations.n_formations
    assert (s1.age == 1).all()
    np.testing.assert_allclose(s1.heading, np.mod(state.heading + 0.2 * plan[0, :, 1, 1] + np.pi, 2 * np.pi) - np.pi)
    # With no plan left the body brakes: robots on their slots get (almost) zero commands.
    s1.age[:] = H
    u, _ = bad.command(world.start, world, s1)
    assert np.abs(u[..., 0]).max() < 1e-9


def test_closed_loop_makes_progress_without_collisions():
    world = build_world(paper_scenario())
    roll = simulate(world, Pipeline(guidance=NmpcGuidance()), horizon=40)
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
