"""Virtual-structure guidance: planned paths, pursuit, batching, closed loop."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formctl.builder import PipelineSpec, build_pipeline
from formctl.dynamics import unicycle_step
from formctl.generators import paper_scenario, random_scenario
from formctl.guidance.paths import _segment_clear, follow_paths, inflated_radii, plan_paths, replan_one
from formctl.guidance.virtual_structure import VirtualStructureGuidance
from formctl.kabsch import centroids, kabsch_align
from formctl.pipeline import Guidance, Pipeline
from formctl.registry import resolve
from formctl.simulator import simulate
from formctl.world import build_world


def test_protocol_and_registry():
    g = resolve("guidance", "virtual")
    assert isinstance(g, VirtualStructureGuidance) and isinstance(g, Guidance) and g.name == "virtual"


@settings(max_examples=15)
@given(st.integers(0, 10_000))
def test_paths_clear_inflated_obstacles_and_join_start_to_goal(seed):
    world = build_world(random_scenario(seed))
    start = centroids(world.start, world.formations)
    paths = plan_paths(world, start, margin=0.35)
    np.testing.assert_allclose(paths[:, :, 0], start)
    np.testing.assert_allclose(paths[:, :, -1], world.goals)
    radii = inflated_radii(world, 0.35)
    for m in range(world.formations.n_formations):
        p = paths[0, m]
        ok = _segment_clear(p[:-1], p[1:], world.obstacles[0, :, :2], radii[0, m] * (1 - 1e-6))
        assert np.diag(ok).all(), f"formation {m}: a path segment enters an inflated obstacle"
        length = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
        assert length >= np.linalg.norm(world.goals[0, m] - start[0, m]) - 1e-9


def test_path_goes_around_a_blocking_obstacle():
    cfg = paper_scenario()
    world = build_world(cfg)
    world = world.take([0])
    obstacles = np.array([[[0.0, 0.0, 1.0], [0.0, 8.0, 0.5], [0.0, -8.0, 0.5]]])
    goals = np.array([[[6.0, 0.0], [6.0, 6.0], [6.0, -6.0]]])
    from dataclasses import replace

    world = replace(world, obstacles=obstacles, goals=goals)
    start = np.array([[[-6.0, 0.0], [-6.0, 6.0], [-6.0, -6.0]]])
    path = plan_paths(world, start, margin=0.35)[0, 0]
    assert len(np.unique(path, axis=0)) > 2  # not the straight line through the obstacle
    np.testing.assert_allclose(np.linalg.norm(path[[0, -1]] - [[-6, 0], [6, 0]], axis=1), 0.0)


def test_a_passage_too_narrow_for_the_full_inflation_is_threaded_not_driven_through():
    from dataclasses import replace

    world = build_world(paper_scenario()).take([0])
    # A wall of obstacles across x = 0 from y = -10 to 10, every gap 1.2 m between edges: closed
    # to the formations' inflated discs (each obstacle grows by rho + d_safe + margin > 0.6 m).
    ys = np.arange(-10.0, 10.01, 2.0)
    obstacles = np.column_stack([np.zeros_like(ys), ys, np.full_like(ys, 0.4)])[None]
    # Starts and goals 0.3 m off an obstacle's line: the straight segments run through obstacles.
    world = replace(world, obstacles=obstacles, goals=np.array([[[6.0, 0.3], [6.0, 4.3], [6.0, -3.7]]]))
    start = np.array([[[-6.0, 0.3], [-6.0, 4.3], [-6.0, -3.7]]])
    assert (inflated_radii(world, 0.35)[0] - 0.4 > 0.6).all()
    paths = plan_paths(world, start, margin=0.35)
    for m in range(3):
        p = paths[0, m]
        ok = _segment_clear(p[:-1], p[1:], obstacles[0, :, :2], np.full(len(ys), 0.4))
        assert np.diag(ok).all(), f"formation {m}: the path runs through an obstacle"
        assert len(np.unique(p, axis=0)) > 2
    # No way at all (the wall closed): the straight segment, as before.
    closed = replace(world, obstacles=np.column_stack([np.zeros(21), np.linspace(-10, 10, 21), np.full(21, 0.6)])[None])
    p = plan_paths(closed, start, margin=0.35)[0, 0]
    np.testing.assert_allclose(np.unique(p, axis=0), np.sort(np.stack([start[0, 0], closed.goals[0, 0]]), axis=0))
    # A re-plan from the same places gives the same answers: the path through a gap (the full
    # discs close it, so a narrower passage), the same path as the plan, and through the closed
    # wall the straight segment instead of no path (a deadlocked formation that a disturbance
    # pushed inside an inflated disc crashed the loop before)
    for m in range(3):
        again = replan_one(world, 0, m, start[0, m], 0.35)
        np.testing.assert_allclose(again, paths[0, m, : len(again)])  # the plan is padded with the goal
        assert (paths[0, m, len(again):] == again[-1]).all()
    np.testing.assert_allclose(replan_one(closed, 0, 0, start[0, 0], 0.35), np.stack([start[0, 0], closed.goals[0, 0]]))
    inside = closed.obstacles[0, 10, :2] + 0.1  # within an obstacle's own radius
    np.testing.assert_allclose(replan_one(closed, 0, 0, inside, 0.35), np.stack([inside, closed.goals[0, 0]]))


def test_follow_paths_straight_line():
    paths = np.array([[[[0.0, 0.0], [10.0, 0.0], [10.0, 0.0]]]])
    arc = np.array([[[0.0, 10.0, 10.0]]])
    c = np.array([[[3.0, 0.5]]])
    target, prog, rem = follow_paths(c, paths, arc, np.zeros((1, 1)), carrot=1.2)
    np.testing.assert_allclose(target, [[[4.2, 0.0]]])
    np.testing.assert_allclose(prog, [[3.0]])
    np.testing.assert_allclose(rem, [[7.5]])
    # Progress never decreases.
    _, prog2, _ = follow_paths(np.array([[[1.0, 0.0]]]), paths, arc, prog, carrot=1.2)
    np.testing.assert_allclose(prog2, [[3.0]])


def test_batched_commands_equal_single_environment_commands():
    cfgs = [random_scenario(s) for s in (1, 2, 3)]
    world = build_world(cfgs)
    g = VirtualStructureGuidance()
    rng = np.random.default_rng(0)
    poses = world.start + rng.normal(0, 0.03, world.start.shape)
    u_all, _ = g.command(poses, world, g.reset(world, poses))
    for b in range(3):
        wb = world.take([b])
        u_b, _ = g.command(poses[b : b + 1], wb, g.reset(wb, poses[b : b + 1]))
        np.testing.assert_allclose(u_all[b], u_b[0], atol=1e-12)


def test_orientation_frame_is_the_kabsch_frame():
    world = build_world(paper_scenario())
    g = VirtualStructureGuidance()
    state = g.reset(world, world.start)
    np.testing.assert_allclose(state.orientation, kabsch_align(world.start, world.formations).angle)


def test_paper_preset_no_projection_reaches_goal_rigidly_with_exact_unicycle_steps():
    world = build_world(paper_scenario())
    roll = simulate(world, Pipeline(guidance=VirtualStructureGuidance()))
    assert roll.success[0] and roll.collisions[0] == 0
    assert roll.formation_error[0] < 0.05
    k = roll.steps[0]
    np.testing.assert_allclose(
        unicycle_step(roll.poses[0, :k], roll.controls[0, :k], world.dt)[..., :2], roll.poses[0, 1 : k + 1, ..., :2],
        atol=1e-12,
    )


def test_random_scenarios_nominal_and_disturbed():
    world = build_world([random_scenario(s) for s in range(12)])
    for noise in (False, True):
        spec = PipelineSpec(guidance="virtual", projection="off", noise=noise)
        roll = simulate(world, build_pipeline(spec), rng=[np.random.default_rng(s) for s in range(12)], record=False)
        assert roll.success.mean() >= 11 / 12
        assert roll.collisions.sum() == 0
        assert roll.formation_error.max() < 0.05


def test_control_projection_keeps_unicycle_and_formation():
    pytest.importorskip("formctl.safety.projection")
    world = build_world(paper_scenario())
    pipe = build_pipeline(PipelineSpec(guidance="virtual", projection="control"))
    roll = simulate(world, pipe)
    k = roll.steps[0]
    assert roll.success[0] and roll.formation_error[0] < 0.05
    np.testing.assert_allclose(
        unicycle_step(roll.poses[0, :k], roll.controls[0, :k], world.dt)[..., :2], roll.poses[0, 1 : k + 1, ..., :2],
        atol=1e-12,
    )


def test_guidance_package_does_not_import_casadi():
    import subprocess
    import sys

    code = "import sys, formctl.guidance; assert 'casadi' not in sys.modules and 'control' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_default_gain_is_the_lqr_design():
    world = build_world(paper_scenario())
    g = VirtualStructureGuidance()
    d = g.tracking_design(world)
    assert d.stable and g.track_gain(world) == d.gain
