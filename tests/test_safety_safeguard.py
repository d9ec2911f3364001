"""No-regret safeguards: the goal fade, the proximity fade and the progress monitor."""

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from formctl.builder import PipelineSpec, build_pipeline, make_gate
from formctl.errors import ConfigError
from formctl.generators import paper_scenario, random_scenario
from formctl.kabsch import centroids
from formctl.safety.gate import ConstantGate, ResidualGate
from formctl.safety.safeguard import (
    ClearanceShieldGate,
    GoalFadeGate,
    ProgressMonitorGate,
    ProximityFadeGate,
    no_regret_gate,
)
from formctl.simulator import make_rngs, simulate
from formctl.world import build_world

WORLD = build_world(paper_scenario())


def _at_distance(world, d):
    """The start poses shifted so that every formation centroid sits ``d`` m from its goal."""
    poses = world.start.copy()
    c = centroids(poses, world.formations)
    direction = (c - world.goals) / np.linalg.norm(c - world.goals, axis=-1, keepdims=True)
    shift = (world.goals + d[..., None] * direction - c)[:, world.formations.group]
    poses[..., :2] += shift
    return poses


@given(st.floats(0.0, 6.0), st.floats(0.1, 3.0))
def test_goal_fade_is_the_base_gate_times_a_ramp(d, fade):
    gate = GoalFadeGate(ConstantGate(1.0), fade)
    lam = gate.gate(_at_distance(WORLD, np.full((1, 3), d)), WORLD)
    expected = np.clip((d - WORLD.goal_radius) / fade, 0.0, 1.0)
    np.testing.assert_allclose(lam, expected, atol=1e-9)


def test_goal_fade_switches_the_residual_off_inside_the_goal_region_only():
    gate = GoalFadeGate(ResidualGate())
    near = gate.gate(_at_distance(WORLD, np.full((1, 3), 0.1)), WORLD)
    far = _at_distance(WORLD, np.full((1, 3), 5.0))
    assert np.all(near == 0.0)
    np.testing.assert_array_equal(gate.gate(far, WORLD), ResidualGate().gate(far, WORLD))


def test_progress_monitor_hands_back_a_stalled_formation_and_only_it():
    gate = ProgressMonitorGate(ConstantGate(1.0), window=10, min_progress=0.25)
    dist = np.array([[5.0, 5.0, 5.0]])
    for k in range(30):
        dist = dist - np.array([[0.1, 0.0, 0.1]])  # formation 1 stalls, the others approach
        lam = gate.gate(_at_distance(WORLD, dist), WORLD)
        if k < 10:
            assert np.all(lam == 1.0)
    group = WORLD.formations.group
    assert np.all(lam[0, group == 1] == 0.0) and np.all(lam[0, group != 1] == 1.0)
    np.testing.assert_array_equal(gate.switched_off, [[False, True, False]])
    gate.reset()
    assert gate.switched_off is None and np.all(gate.gate(_at_distance(WORLD, dist), WORLD)[0, group != 1] == 1.0)


def test_rearmed_monitor_hands_a_formation_back_and_forth_one_window_at_a_time():
    """Off after a stalled window; on again only after a whole window stalled under the guidance."""
    window = 10
    once = ProgressMonitorGate(ConstantGate(1.0), window=window, min_progress=0.25)
    rearmed = ProgressMonitorGate(ConstantGate(1.0), window=window, min_progress=0.25, rearm=True)
    group = WORLD.formations.group
    dist = np.array([[5.0, 5.0, 5.0]])
    states = []
    for k in range(4 * window + 4):
        # formation 0 always stalls; formation 2 stalls until step 15, then approaches
        dist = dist - np.array([[0.0, 0.1, 0.0 if k < 15 else 0.1]])
        poses = _at_distance(WORLD, dist)
        lam_once, lam = once.gate(poses, WORLD), rearmed.gate(poses, WORLD)
        states.append(lam[0, group == 0][0])
        assert np.all(lam_once[0, group == 0] == (1.0 if k < window else 0.0))
        assert np.all(lam[0, group == 1] == 1.0)
    # formation 0: on for steps 0..window-1, off for the next window + 1 calls, then on again, ...
    switches = [k for k in range(1, len(states)) if states[k] != states[k - 1]]
    assert switches == [window + k * (window + 1) for k in range(4)]
    # formation 2 made progress under the guidance after its hand-over: it stays off
    assert np.all(lam[0, group == 2] == 0.0)
    np.testing.assert_array_equal(rearmed.switched_off, [[False, False, True]])  # 0 was just handed back
    np.testing.assert_array_equal(rearmed.rearmed, [[True, False, False]])


def test_rearmed_monitor_keeps_a_formation_that_reached_its_goal_off():
    gate = ProgressMonitorGate(ConstantGate(1.0), window=5, rearm=True)
    group = WORLD.formations.group
    at_goal = _at_distance(WORLD, np.array([[0.05, 3.0, 3.0]]))
    for _ in range(30):  # it sits still at the goal: a stall, but the guidance settled it
        lam = gate.gate(at_goal, WORLD)
    assert np.all(lam[0, group == 0] == 0.0)


def test_progress_monitor_hands_over_inside_the_settle_region():
    gate = ProgressMonitorGate(ConstantGate(1.0), window=100, settle=0.3)
    lam = gate.gate(_at_distance(WORLD, np.array([[0.4, 3.0, 3.0]])), WORLD)
    assert np.all(lam[0, WORLD.formations.group == 0] == 0.0) and np.all(lam[0, WORLD.formations.group != 0] == 1.0)


@pytest.mark.parametrize("kwargs,field", [(dict(window=0), "window"), (dict(window=2.5), "window"),
                                          (dict(min_progress=-1.0), "min_progress"), (dict(settle=np.nan), "settle"),
                                          (dict(rearm="yes"), "rearm")])
def test_bad_monitor_parameters_are_refused(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        ProgressMonitorGate(ConstantGate(1.0), **kwargs)
    with pytest.raises(ConfigError, match="fade"):
        GoalFadeGate(ConstantGate(1.0), fade=0.0)


def test_named_gates_and_the_monitor_reset_between_runs():
    assert isinstance(make_gate("no-regret"), ClearanceShieldGate)
    assert isinstance(make_gate("goal-fade"), GoalFadeGate)
    pipe = build_pipeline(PipelineSpec(controller="random", gate="no-regret"))
    world = build_world([random_scenario(s) for s in (1, 2)])
    a = simulate(world, pipe, rng=make_rngs([0, 1]), horizon=120)
    b = simulate(world, pipe, rng=make_rngs([0, 1]), horizon=120)  # same objects: the monitor must start fresh
    np.testing.assert_array_equal(a.poses, b.poses)
    gate = no_regret_gate(ResidualGate())
    assert isinstance(gate, ClearanceShieldGate) and (gate.horizon, gate.ramp, gate.projection) == (1.0, 1.0, None)
    monitor = gate.base
    assert isinstance(monitor, ProgressMonitorGate) and monitor.settle == 0.0 and monitor.rearm
    assert isinstance(monitor.base, ResidualGate)
    assert isinstance(no_regret_gate(ResidualGate(), shield=None), ProgressMonitorGate)
    faded = no_regret_gate(ResidualGate(), fade=1.0, proximity=1.0).base
    assert isinstance(faded.base, GoalFadeGate) and isinstance(faded.base.base, ProximityFadeGate)
    # the pipeline's shield predicts with the pipeline's own state projection
    assert pipe.gate.projection is pipe.projection and pipe.projection is not None
    # a safety filter after the gate keeps the clearance itself: no shield before it
    filtered = build_pipeline(PipelineSpec(controller="random", gate="no-regret", filter="central"))
    assert isinstance(filtered.gate, ProgressMonitorGate) and filtered.gate.rearm
    assert isinstance(make_gate("no-regret", filtered=True), ProgressMonitorGate)
    # the stateless shield (trainable): over the min rule, dropped in front of a filter
    shield = make_gate("shield", 3.0, 0.1, pipe.projection)
    assert isinstance(shield, ClearanceShieldGate) and shield.projection is pipe.projection
    assert shield.base == ResidualGate(3.0, 0.1) and make_gate("shield", filtered=True) == ResidualGate()


def test_paper_preset_keeps_the_paper_gate():
    assert PipelineSpec().gate == "min-rule"


@given(st.floats(-12.0, 12.0), st.floats(-12.0, 12.0), st.floats(0.1, 2.0), st.integers(0, 11))
def test_proximity_fade_is_the_base_gate_times_the_clearance_ramp(x, y, ramp, robot):
    # Move one robot anywhere; its lambda follows its smallest margin, computed here by hand.
    poses = WORLD.start.copy()
    poses[0, robot, :2] = (x, y)
    lam = ProximityFadeGate(ConstantGate(1.0), ramp).gate(poses, WORLD)
    p, group = poses[0, :, :2], WORLD.formations.group
    for i in range(WORLD.n_robots):
        margins = [np.linalg.norm(p[i] - o[:2]) - o[2] - WORLD.d_safe for o in WORLD.obstacles[0]]
        margins += [np.linalg.norm(p[i] - p[j]) - WORLD.d_min for j in range(WORLD.n_robots) if group[j] != group[i]]
        assert lam[0, i] == pytest.approx(np.clip(min(margins) / ramp, 0.0, 1.0), abs=1e-12)


def test_proximity_fade_is_off_at_contact_and_ignores_the_own_formation():
    poses = WORLD.start.copy()
    o = WORLD.obstacles[0, 0]
    poses[0, 0, :2] = o[:2] + [o[2] + WORLD.d_safe, 0.0]  # on the margin of obstacle 0
    lam = ProximityFadeGate(ResidualGate()).gate(poses, WORLD)
    assert lam[0, 0] == pytest.approx(0.0, abs=1e-12)
    # A lone formation: nothing of another formation near, no obstacle: the base gate, unchanged.
    solo = build_world(random_scenario(3)).take([0])
    from dataclasses import replace

    solo = replace(solo, obstacles=solo.obstacles[:, :0])
    one = solo.formations.group == 0
    p = solo.start.copy()
    p[0, ~one, :2] += 100.0  # the other formations far away
    np.testing.assert_array_equal(ProximityFadeGate(ConstantGate(0.7)).gate(p, solo)[0, one], 0.7)


def test_bad_proximity_ramp_is_refused():
    with pytest.raises(ConfigError, match="gate.ramp"):
        ProximityFadeGate(ConstantGate(1.0), 0.0)
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="gate.lookahead"):
            ProximityFadeGate(ConstantGate(1.0), 1.0, bad)


def _hand_margins(poses, world):
    """Every robot's margins to every obstacle and every other formation's robot, by hand (dict of lists)."""
    p, group = poses[0, :, :2], world.formations.group
    out = {}
    for i in range(world.n_robots):
        obs = [np.linalg.norm(p[i] - o[:2]) - o[2] - world.d_safe for o in world.obstacles[0]]
        rob = [np.linalg.norm(p[i] - p[j]) - world.d_min for j in range(world.n_robots) if group[j] != group[i]]
        out[i] = obs + rob
    return out


@given(st.integers(0, 11), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.2, 2.0), st.floats(0.1, 3.0))
def test_lookahead_extrapolates_shrinking_margins_and_never_gives_more_residual(robot, dx, dy, ramp, lookahead):
    # Two calls: the start, then one robot moved by (dx, dy) * dt. Every margin that shrank is
    # extrapolated `lookahead` s at its rate; the result is never above the stateless gate's.
    before = WORLD.start.copy()
    after = before.copy()
    after[0, robot, :2] += np.array([dx, dy]) * WORLD.dt
    gate = ProximityFadeGate(ConstantGate(1.0), ramp, lookahead)
    first = gate.gate(before, WORLD)
    np.testing.assert_array_equal(first, ProximityFadeGate(ConstantGate(1.0), ramp).gate(before, WORLD))
    lam = gate.gate(after, WORLD)
    stateless = ProximityFadeGate(ConstantGate(1.0), ramp).gate(after, WORLD)
    assert np.all(lam <= stateless + 1e-12)
    m0, m1 = _hand_margins(before, WORLD), _hand_margins(after, WORLD)
    steps = lookahead / WORLD.dt
    for i in range(WORLD.n_robots):
        predicted = [b + steps * min(b - a, 0.0) for a, b in zip(m0[i], m1[i])]
        expected = np.clip(min(min(m1[i]), *predicted) / ramp, 0.0, 1.0)
        assert lam[0, i] == pytest.approx(expected, abs=1e-9)


def test_lookahead_on_a_robot_driving_at_an_obstacle_and_reset():
    # Robot 0 alone in front of obstacle 0, 2 m of margin, driving at it at 1 m/s: with 1 s of
    # look-ahead its predicted margin is 1 m, lambda = 1 / 2 with a 2 m ramp (0 + 1 when stateless).
    from dataclasses import replace

    world = replace(WORLD, obstacles=WORLD.obstacles[:, :1])
    o = world.obstacles[0, 0]
    poses = world.start.copy()
    poses[0, :, :2] += 100.0  # every other robot far away
    edge = o[2] + world.d_safe
    poses[0, 0, :2] = o[:2] + [edge + 2.0 + world.dt, 0.0]
    gate = ProximityFadeGate(ConstantGate(1.0), 2.0, 1.0)
    assert gate.gate(poses, world)[0, 0] == pytest.approx(1.0)
    poses[0, 0, 0] -= world.dt  # 1 m/s for one step: margin 2.0 m
    assert gate.gate(poses, world)[0, 0] == pytest.approx(0.5)
    gate.reset()  # a new run: no rate known yet
    assert gate.gate(poses, world)[0, 0] == pytest.approx(1.0)
    # moving away is not extrapolated
    poses[0, 0, 0] += 2 * world.dt
    assert gate.gate(poses, world)[0, 0] == pytest.approx(1.0)
    # another batch size starts afresh instead of mixing environments
    two = build_world([paper_scenario(), paper_scenario()])
    assert gate.gate(two.start, two).shape == (2, two.n_robots)


def test_no_regret_gate_takes_the_proximity_fade_with_its_lookahead_on_request():
    prox = no_regret_gate(ResidualGate(), proximity=1.0).base.base
    assert isinstance(prox, ProximityFadeGate) and prox.ramp == 1.0 and prox.lookahead == 1.0
    assert no_regret_gate(ResidualGate(), proximity=1.0, lookahead=0.0).base.base.lookahead == 0.0


def test_fade_gate_is_the_stateless_proximity_fade():
    gate = make_gate("fade")
    assert isinstance(gate, ProximityFadeGate)
    assert gate.lookahead == 0.0 and gate.ramp == 1.0 and isinstance(gate.base, ResidualGate)
    poses = _at_distance(WORLD, np.full((1, 3), 3.0))
    expected = ProximityFadeGate(ResidualGate(), 1.0).gate(poses, WORLD)
    np.testing.assert_array_equal(gate.gate(poses, WORLD), expected)
    np.testing.assert_array_equal(gate.gate(poses, WORLD), expected)  # no state: the same again


def test_training_environments_take_fade_and_refuse_no_regret():
    pytest.importorskip("torch")
    from formctl.rl.env import EnvConfig, FormationVecEnv

    env = FormationVecEnv(EnvConfig(gate="fade", horizon=5), [random_scenario(1)], [1])
    env.observe()
    res = env.step(np.zeros((1, env.n_robots, 2), dtype=np.float32))
    assert np.all(np.isfinite(res.reward))
    with pytest.raises(ConfigError, match="goal-fade, fade or shield"):
        EnvConfig(gate="no-regret")


def test_no_regret_keeps_the_residual_to_the_goal_and_ends_an_orbit():
    # Formation 0 circles its goal 0.3 m away (outside the 0.18 m radius), the others approach.
    gate = no_regret_gate(ConstantGate(1.0), proximity=None)
    group = WORLD.formations.group
    far = np.linspace(6.0, 3.0, 60)
    for k in range(60):
        lam = gate.gate(_at_distance(WORLD, np.array([[0.3, far[k], far[k]]])), WORLD)
        if k < 50:  # near the goal but within the window: still the residual's (no settle region)
            assert np.all(lam[0, group == 0] == 1.0), k
    assert np.all(lam[0, group == 0] == 0.0)  # no progress over 50 steps: handed to the guidance
    assert np.all(lam[0, group != 0] == 1.0)


@pytest.mark.parametrize("speed,handed_back", [(0.1, True), (0.3, False)])
def test_no_regret_hands_a_crawling_formation_to_the_guidance(speed, handed_back):
    # Formation 0 approaches its goal at ``speed`` m/s from 12 m away: below 2 m per 50 steps
    # (0.2 m/s) it is stalled, above it keeps its residual.
    gate = no_regret_gate(ConstantGate(1.0), shield=None)
    group = WORLD.formations.group
    assert gate.min_progress == 2.0 and gate.window == 50
    for k in range(52):
        d = np.array([[12.0 - speed * WORLD.dt * k, 12.0, 12.0 - 0.5 * WORLD.dt * k]])
        lam = gate.gate(_at_distance(WORLD, d), WORLD)
    assert np.all(lam[0, group == 0] == (0.0 if handed_back else 1.0))
    assert np.all(lam[0, group == 1] == 0.0) and np.all(lam[0, group == 2] == 1.0)


def _lone_robot_at_obstacle(gap: float):
    """WORLD with obstacle 0 only, every robot 100 m away but robot 0, which faces the obstacle ``gap`` m from its margin."""
    from dataclasses import replace

    world = replace(WORLD, obstacles=WORLD.obstacles[:, :1])
    o = world.obstacles[0, 0]
    poses = world.start.copy()
    poses[0, :, :2] += 100.0
    poses[0, 0] = (o[0] + o[2] + world.d_safe + gap, o[1], np.pi)  # heading -x, at the obstacle
    return world, poses


@given(st.floats(0.0, 0.6), st.floats(0.05, 2.0), st.integers(1, 8))
def test_shield_prediction_is_the_closed_form_straight_line(v, horizon, substeps):
    world, poses = _lone_robot_at_obstacle(3.0)
    shield = ClearanceShieldGate(ConstantGate(1.0), horizon=horizon, substeps=substeps)
    controls = np.zeros((1, world.n_robots, 2))
    controls[0, 0, 0] = v
    clearance = shield.predicted_clearance(poses, controls, world)
    # driving straight at the obstacle: the smallest margin is the last one, 3 m - v * horizon
    assert clearance[0, 0] == pytest.approx(3.0 - min(v, world.v_max) * horizon, abs=1e-9)


def test_shield_cuts_a_residual_toward_a_contact_and_keeps_one_away_from_it():
    world, poses = _lone_robot_at_obstacle(0.3)
    shield = ClearanceShieldGate(ConstantGate(1.0))
    group = world.formations.group
    u_g = np.zeros((1, world.n_robots, 2))
    toward, away = np.zeros_like(u_g), np.zeros_like(u_g)
    toward[0, 0, 0], away[0, 0, 0] = 0.3, -0.3
    lam = shield.gate_actions(poses, world, u_g, toward)
    assert np.all(lam[0, group == 0] == 0.0) and np.all(lam[0, group != 0] == 1.0)  # the whole formation
    assert np.all(shield.gate_actions(poses, world, u_g, away) == 1.0)
    # beyond the ramp along the whole prediction a residual may close in
    far_world, far = _lone_robot_at_obstacle(3.0)
    assert np.all(shield.gate_actions(far, far_world, u_g, toward) == 1.0)


@given(st.integers(0, 2**32 - 1), st.floats(0.2, 2.0))
def test_shield_keeps_a_formation_only_where_its_predicted_clearance_is_no_worse(seed, ramp):
    rng = np.random.default_rng(seed)
    poses = WORLD.start.copy()
    poses[..., :2] += rng.normal(0.0, 1.5, poses[..., :2].shape)
    bounds = np.array([WORLD.v_max, WORLD.omega_max])
    u_g = rng.uniform(-1, 1, poses.shape[:2] + (2,)) * bounds
    u_res = rng.uniform(-1, 1, poses.shape[:2] + (2,)) * bounds
    base = rng.uniform(0.2, 1.0, poses.shape[:2])

    class Fixed:
        def gate(self, poses, world):
            return base

    shield = ClearanceShieldGate(Fixed(), ramp=ramp)
    lam = shield.gate_actions(poses, WORLD, u_g, u_res)
    alone = shield.predicted_clearance(poses, u_g, WORLD)
    joint = shield.predicted_clearance(poses, u_g + base[..., None] * u_res, WORLD)
    applied = shield.predicted_clearance(poses, u_g + lam[..., None] * u_res, WORLD)
    passes = []
    for m in range(WORLD.formations.n_formations):
        robots = WORLD.formations.group == m
        assert np.all((lam[0, robots] == base[0, robots]) | (lam[0, robots] == 0.0))  # all or nothing
        passes.append(joint[0, robots].min() >= min(alone[0, robots].min(), ramp))
        if lam[0, robots].max() > 0:
            assert passes[-1]  # only what the joint prediction kept survives
        # what is applied leaves no formation worse off, with or without its residual
        assert applied[0, robots].min() >= min(alone[0, robots].min(), ramp)
    if all(passes):
        np.testing.assert_array_equal(lam, base)
    # no residual, nothing to cut
    np.testing.assert_array_equal(shield.gate_actions(poses, WORLD, u_g, np.zeros_like(u_res)), base)


def _robots_in_a_row(*xs: float):
    """WORLD without obstacles, every robot 100 m away but one robot of each of the first formations.

    The robot of formation k stands at ``(xs[k], 0)`` facing +x; returns the world, poses and those robots.
    """
    from dataclasses import replace

    world = replace(WORLD, obstacles=WORLD.obstacles[:, :0])
    group = world.formations.group
    poses = world.start.copy()
    poses[0, :, :2] = 100.0 + 10.0 * np.arange(world.n_robots)[:, None]
    robots = [int(np.flatnonzero(group == k)[0]) for k in range(len(xs))]
    for r, x in zip(robots, xs, strict=True):
        poses[0, r] = (x, 0.0, 0.0)
    return world, poses, robots


def test_shield_checks_the_selection_it_applies():
    # a, b, c in a row, 0.5 and 0.4 m beyond d_min. a's residual follows b and b's drives at c
    # (0.2 m/s each): jointly a loses nothing, b closes in on c and is cut. With b left to the
    # guidance (standing still), a now closes in on b: the applied selection cuts a as well.
    d = WORLD.d_min
    world, poses, (a, b, c) = _robots_in_a_row(0.0, d + 0.5, 2 * d + 0.9)
    group = world.formations.group
    u_g, u_res = np.zeros((1, world.n_robots, 2)), np.zeros((1, world.n_robots, 2))
    u_res[0, [a, b], 0] = 0.2
    lam = ClearanceShieldGate(ConstantGate(1.0)).gate_actions(poses, world, u_g, u_res)
    assert np.all(lam[0, group == group[a]] == 0.0) and np.all(lam[0, group == group[b]] == 0.0)
    # a alone following b that drives away from it: nobody is worse off, both keep
    u_res[0, c, 0] = 0.2
    lam = ClearanceShieldGate(ConstantGate(1.0)).gate_actions(poses, world, u_g, u_res)
    assert np.all(lam == 1.0)


class _Hold:
    """A stateless backup law that commands the same controls whatever the poses."""

    stateless = True
    name = "hold"

    def __init__(self, controls):
        self.controls = controls

    def reset(self, world, poses):
        return None

    def command(self, poses, world, state):
        return self.controls, None


@given(st.floats(0.0, 0.6), st.floats(0.0, 0.6), st.sampled_from([0.2, 1.0, 4.0]))
def test_backup_prediction_is_one_step_of_the_control_then_the_backup(v, v_backup, horizon):
    world, poses = _lone_robot_at_obstacle(3.0)
    controls, held = np.zeros((1, world.n_robots, 2)), np.zeros((1, world.n_robots, 2))
    controls[0, 0, 0], held[0, 0, 0] = v, v_backup
    shield = ClearanceShieldGate(ConstantGate(1.0), backup=_Hold(held), backup_horizon=horizon)
    clearance = shield.backup_clearance(poses, controls, world)
    steps = round(horizon / world.dt)
    # straight at the obstacle: v for one step of dt, then the backup's v_backup for the horizon
    assert clearance[0, 0] == pytest.approx(3.0 - (v + v_backup * steps) * world.dt, abs=1e-9)
    # a backup that holds the candidate's control is the held prediction over (1 + steps) dt
    same = ClearanceShieldGate(ConstantGate(1.0), backup=_Hold(controls), backup_horizon=horizon)
    plain = ClearanceShieldGate(ConstantGate(1.0), horizon=(1 + steps) * world.dt, substeps=1 + steps)
    np.testing.assert_allclose(same.backup_clearance(poses, controls, world),
                               plain.predicted_clearance(poses, controls, world), atol=1e-12)
    with pytest.raises(ConfigError, match="gate.backup"):
        plain.backup_clearance(poses, controls, world)


def test_backup_shield_judges_where_the_guidance_goes_from_the_next_state():
    # Robot 0 drives at an obstacle 2 m beyond its margin at 0.3 m/s; the guidance (the
    # backup) would then speed up to 0.5 m/s for 4 s and reach it. Held for 1 s, a residual of
    # +0.2 m/s stays beyond the 1 m ramp and passes; one step of it followed by the backup
    # ends 0.04 m closer than the guidance's own step, so it is cut. A braking residual passes.
    world, poses = _lone_robot_at_obstacle(2.0)
    group = world.formations.group
    u_g, fast = np.zeros((1, world.n_robots, 2)), np.zeros((1, world.n_robots, 2))
    u_g[0, 0, 0], fast[0, 0, 0] = 0.3, 0.5
    brake, push = np.zeros_like(u_g), np.zeros_like(u_g)
    brake[0, 0, 0], push[0, 0, 0] = -0.2, 0.2
    held = ClearanceShieldGate(ConstantGate(1.0))
    assert np.all(held.gate_actions(poses, world, u_g, push) == 1.0)
    shield = ClearanceShieldGate(ConstantGate(1.0), backup=_Hold(fast))
    assert np.all(shield.gate_actions(poses, world, u_g, brake) == 1.0)
    lam = shield.gate_actions(poses, world, u_g, push)
    assert np.all(lam[0, group == 0] == 0.0) and np.all(lam[0, group != 0] == 1.0)


class _KeepsState:
    """A guidance law with state that says nothing about how it treats it: no backup."""

    name = "keeps-state"

    def reset(self, world, poses):
        return {"calls": 0}

    def command(self, poses, world, state):
        state["calls"] += 1  # changes its state in place: the shield must not roll it out
        return np.zeros(poses.shape[:2] + (2,)), state


def test_make_gate_gives_the_shield_a_stateless_or_pure_guidance_as_backup():
    from formctl.builder import BACKUP_HORIZON

    paper = build_pipeline(PipelineSpec(controller="zero", gate="no-regret"))
    assert paper.gate.backup is paper.guidance and paper.gate.backup_horizon == BACKUP_HORIZON
    assert paper.gate.horizon == 1.0 and not paper.gate.takes_guidance_state
    virtual = build_pipeline(PipelineSpec(controller="zero", gate="no-regret", guidance="virtual"))
    assert virtual.gate.backup is virtual.guidance and virtual.gate.horizon == 1.0
    assert virtual.gate.takes_guidance_state
    shield = build_pipeline(PipelineSpec(controller="zero", gate="shield"))
    assert shield.gate.backup is shield.guidance
    assert make_gate("no-regret", guidance=_KeepsState()).backup is None


def _virtual_world_and_state():
    from formctl.guidance.virtual_structure import VirtualStructureGuidance

    world = build_world(random_scenario(np.random.default_rng(5)))
    law = VirtualStructureGuidance()
    state = law.reset(world, world.start)
    for _ in range(3):  # a state that has moved on from the reset
        u, state = law.command(world.start, world, state)
    return world, law, state


def test_stateful_backup_is_rolled_out_from_a_copy_of_the_guidance_state():
    # The backup prediction with the virtual structure equals the loop written out by hand
    # (one step of the control, then the law from the given state), and leaves that state alone.
    import copy

    from formctl.dynamics import clip_controls, unicycle_step
    from formctl.kabsch import KabschProjection

    world, law, state = _virtual_world_and_state()
    before = copy.deepcopy(state)
    proj = KabschProjection()
    shield = ClearanceShieldGate(ConstantGate(1.0), backup=law, backup_horizon=1.0, projection=proj)
    u = np.random.default_rng(0).uniform(-0.5, 0.5, world.start.shape[:2] + (2,))
    got = shield.backup_clearance(world.start, u, world, state)
    p, s, robots, obs = world.start, state, np.inf, np.inf
    for k in range(1 + round(1.0 / world.dt)):
        if k:
            c, s = law.command(p, world, s)
        p = proj.project(unicycle_step(p, clip_controls(u if k == 0 else c, world.v_max, world.omega_max), world.dt), world)
        r, o = _margins_reference(p, world.formations.group, world.obstacles, world.d_min, world.d_safe)
        robots, obs = np.minimum(robots, r), np.minimum(obs, o)
    np.testing.assert_allclose(got, np.minimum(robots, obs), rtol=0, atol=1e-12)
    for f in ("paths", "arclength", "progress", "orientation", "body_velocity", "best_remaining", "stall", "hold"):
        np.testing.assert_array_equal(getattr(state, f), getattr(before, f), err_msg=f)
    with pytest.raises(ConfigError, match="keeps state"):
        shield.backup_clearance(world.start, u, world)


def test_pipeline_hands_a_stateful_backup_shield_the_guidance_state(monkeypatch):
    pipe = build_pipeline(PipelineSpec(controller="residual-td3", gate="no-regret", guidance="virtual"))
    world = build_world(random_scenario(np.random.default_rng(8)))
    state = pipe.reset(world, world.start)
    seen = []
    inner = type(pipe.gate).gate_actions

    def spy(self, poses, world, u_guide, u_res, guidance_state=None):
        seen.append(guidance_state)
        return inner(self, poses, world, u_guide, u_res, guidance_state=guidance_state)

    monkeypatch.setattr(type(pipe.gate), "gate_actions", spy)
    res = pipe.step(world.start, world, state)
    _, expected = pipe.guidance.command(world.start, world, pipe.guidance.reset(world, world.start))
    assert len(seen) == 1 and seen[0] is res.guidance_state  # the next state, the one the loop keeps
    np.testing.assert_array_equal(seen[0].progress, expected.progress)


def test_take_guidance_state_slices_every_per_environment_array():
    from formctl.pipeline import take_guidance_state

    world, law, state = _virtual_world_and_state()
    both = build_world([random_scenario(np.random.default_rng(5))] * 3)
    state3 = law.reset(both, both.start)
    taken = take_guidance_state(state3, np.array([2, 0, 0]), 3)
    assert taken.paths.shape[0] == 3 and taken.progress.shape == (3, both.formations.n_formations)
    np.testing.assert_array_equal(taken.paths[1], state3.paths[0])
    assert take_guidance_state(None, np.array([0]), 1) is None
    with pytest.raises(ValueError, match="'paths'.*expected 2 environments"):
        take_guidance_state(state, np.array([0]), 2)  # the state holds one environment, not two
    with pytest.raises(ValueError, match="not a dataclass"):
        take_guidance_state({"calls": 0}, np.array([0]), 1)


def test_pipeline_hands_the_shield_the_controls():
    from formctl.pipeline import ActionGate, Pipeline

    world, poses = _lone_robot_at_obstacle(0.3)

    class Toward:
        name = "toward"

        def residual(self, poses, world, u_guide):
            out = np.zeros(poses.shape[:2] + (2,))
            out[..., 0] = 0.3
            return out

    pipe = build_pipeline(PipelineSpec(controller="zero"))
    shielded = Pipeline(pipe.guidance, Toward(), ClearanceShieldGate(ConstantGate(1.0)))
    assert isinstance(shielded.gate, ActionGate)
    _, _, record = shielded.control(poses, world, shielded.reset(world, poses))
    assert np.all(record.lam[0, world.formations.group == 0] == 0.0)
    np.testing.assert_array_equal(record.u_proposed, record.u_guide + record.lam[..., None] * record.u_res)


@pytest.mark.parametrize("kwargs,field", [(dict(horizon=0.0), "horizon"), (dict(horizon=np.inf), "horizon"),
                                          (dict(ramp=-1.0), "ramp"), (dict(ramp=np.nan), "ramp"),
                                          (dict(substeps=0), "substeps"), (dict(substeps=2.0), "substeps"),
                                          (dict(floor=np.nan), "floor"), (dict(isolate=1), "isolate"), (dict(hold=np.inf), "hold"),
                                          (dict(backup="paper"), "backup"), (dict(backup_horizon=0.0), "backup_horizon"),
                                          (dict(backup_ramp=-0.1), "backup_ramp"),
                                          (dict(fewer_contacts=1), "fewer_contacts"), (dict(full_weight="yes"), "full_weight")])
def test_bad_shield_parameters_are_refused(kwargs, field):
    with pytest.raises(ConfigError, match=f"gate.{field}"):
        ClearanceShieldGate(ConstantGate(1.0), **kwargs)


def _robot_facing_another_formation(gap: float):
    """WORLD without obstacles, every robot 100 m away but robot 0 and one robot of another formation.

    Robot 0 faces the other robot along -x, ``gap`` m beyond ``d_min``; the other stands still.
    """
    from dataclasses import replace

    world = replace(WORLD, obstacles=WORLD.obstacles[:, :0])
    group = world.formations.group
    other = int(np.flatnonzero(group != group[0])[0])
    poses = world.start.copy()
    poses[0, :, :2] = 100.0 + 10.0 * np.arange(world.n_robots)[:, None]
    poses[0, other] = (0.0, 0.0, 0.0)
    poses[0, 0] = (world.d_min + gap, 0.0, np.pi)
    return world, poses


class _Rearmed:
    """A base gate (lambda = 1) that reports formation 0 as re-armed by the progress monitor."""

    def __init__(self, n_formations: int):
        self.rearmed = np.array([[True] + [False] * (n_formations - 1)])

    def gate(self, poses, world):
        return np.ones(poses.shape[:2])


def test_shield_lets_a_rearmed_formation_close_in_on_another_down_to_the_floor():
    # The guidance stands still; the residual drives robot 0 from 0.3 m of margin to another
    # formation's robot to 0.3 - v m in 1 s: cut, unless the monitor reports the formation
    # re-armed (the guidance stalled too) and 0.3 - v stays above the floor.
    world, poses = _robot_facing_another_formation(0.3)
    group = world.formations.group
    u_g = np.zeros((1, world.n_robots, 2))

    def toward(v):
        out = np.zeros_like(u_g)
        out[0, 0, 0] = v
        return out

    def kept(shield, v):
        return bool(np.all(shield.gate_actions(poses, world, u_g, toward(v))[0, group == 0] == 1.0))

    rearmed = _Rearmed(world.formations.n_formations)
    assert ClearanceShieldGate(rearmed).floor == 0.25
    assert not kept(ClearanceShieldGate(ConstantGate(1.0)), 0.04)  # not re-armed: no closing in
    # hold=None: the re-armed rule wherever the formation stalled
    assert kept(ClearanceShieldGate(rearmed, hold=None), 0.04)  # 0.26 m >= 0.25 m
    assert not kept(ClearanceShieldGate(rearmed, hold=None), 0.2)  # 0.10 m < 0.25 m
    assert kept(ClearanceShieldGate(rearmed, hold=None, floor=0.05), 0.2)
    assert not kept(ClearanceShieldGate(rearmed, hold=None, floor=None), 0.04)
    assert kept(ClearanceShieldGate(rearmed, hold=None), -0.2)  # away from it: kept as for any formation
    # the default (hold=0): there is no obstacle, so the formation stalled in the open and is
    # shielded like any other
    assert ClearanceShieldGate(rearmed).hold == 0.0
    assert not kept(ClearanceShieldGate(rearmed), 0.04)
    assert kept(ClearanceShieldGate(rearmed), -0.2)


@given(st.floats(-0.25, 1.0), st.floats(0.01, 0.6), st.one_of(st.none(), st.floats(-0.2, 0.5)))
def test_shield_does_not_count_obstacles_for_a_formation_rearmed_against_one(gap, v, hold):
    # Robot 0 drives at an obstacle (gap m beyond its margin, v m/s) while the guidance stands
    # still there: a re-armed formation keeps its residual whatever the obstacle clearance becomes
    # if the guidance holds it within `hold` of the margin (None: anywhere); any other formation,
    # and one re-armed in the open, is cut as soon as the residual closes in within the ramp.
    assume(hold is None or abs(gap - hold) > 1e-9)
    world, poses = _lone_robot_at_obstacle(gap)
    group = world.formations.group
    u_g = np.zeros((1, world.n_robots, 2))
    u_res = np.zeros_like(u_g)
    u_res[0, 0, 0] = v
    shield = ClearanceShieldGate(_Rearmed(world.formations.n_formations), hold=hold)
    rearmed = shield.gate_actions(poses, world, u_g, u_res)
    assert np.all(rearmed[0, group != 0] == 1.0)
    np.testing.assert_array_equal(rearmed[0, group == 0], 1.0 if hold is None or gap < hold else 0.0)
    plain = ClearanceShieldGate(ConstantGate(1.0)).gate_actions(poses, world, u_g, u_res)
    assert np.all(plain[0, group == 0] == 0.0)
    # floor=None: re-armed formations are shielded like the others
    off = ClearanceShieldGate(_Rearmed(world.formations.n_formations), floor=None).gate_actions(poses, world, u_g, u_res)
    np.testing.assert_array_equal(off, plain)


@pytest.mark.parametrize("isolate", [True, False])
def test_shield_keeps_a_braking_residual_that_only_the_joint_prediction_condemns(isolate):
    # Robot 0 and a robot of another formation drive at each other at 0.2 m/s each, 0.8 m beyond
    # d_min. Robot 0's residual brakes (-0.3 m/s), the other's closes in (+0.5 m/s). Jointly the
    # pair closes at 0.6 m/s, worse than the guidance's 0.4, so both are cut; judged with the
    # other formation under the guidance, robot 0's residual opens the gap (0.1 m/s) and is kept,
    # and the pair with it alone is no worse off either.
    world, poses = _robot_facing_another_formation(0.8)
    group = world.formations.group
    other = int(np.flatnonzero(group != group[0])[0])
    u_g, u_res = np.zeros((1, world.n_robots, 2)), np.zeros((1, world.n_robots, 2))
    u_g[0, [0, other], 0] = 0.2
    u_res[0, 0, 0], u_res[0, other, 0] = -0.3, 0.5
    lam = ClearanceShieldGate(ConstantGate(1.0), isolate=isolate).gate_actions(poses, world, u_g, u_res)
    assert np.all(lam[0, group == group[other]] == 0.0)
    assert np.all(lam[0, group == group[0]] == (1.0 if isolate else 0.0))
    # whatever it keeps, every kept formation is no worse off than under the guidance alone
    shield = ClearanceShieldGate(ConstantGate(1.0))
    alone = shield.predicted_clearance(poses, u_g, world)[0]
    final = shield.predicted_clearance(poses, u_g + lam[..., None] * u_res, world)[0]
    for f in np.unique(group[lam[0] > 0]):
        assert final[group == f].min() >= min(alone[group == f].min(), shield.ramp)


def test_no_regret_td3_makes_no_contact_on_near_wall_crossings_the_held_shield_let_through():
    # Seeds where TD3 under the 1 s held-control shield touched another formation near the wall
    # (the guidance alone touches nothing on 1000 such seeds): the backup shield keeps them clear.
    pytest.importorskip("torch")
    from formctl.evaluation import noise_rng, scenario_configs

    seeds = [170057, 170234, 170543]
    world = build_world([scenario_configs("family:near-wall", 1, s)[0] for s in seeds])
    pipe = build_pipeline(PipelineSpec(controller="residual-td3", gate="no-regret"))
    roll = simulate(world, pipe, rng=[noise_rng(s) for s in seeds], horizon=120)
    assert [roll.episode(j)["collisions"] for j in range(len(seeds))] == [0, 0, 0]
    held = _held_shield(pipe)
    roll = simulate(world, held, rng=[noise_rng(s) for s in seeds], horizon=120)
    assert sum(roll.episode(j)["collisions"] for j in range(len(seeds))) > 0  # the case is real


def _held_shield(pipe):
    """``pipe`` with the 1 s held-control shield of earlier versions (no backup)."""
    from dataclasses import replace

    return replace(pipe, gate=replace(pipe.gate, backup=None))


def _margins_reference(poses, group, obstacles, d_min, d_safe):
    """The numpy formula of the shield's margins (the compiled kernel must equal it bit for bit)."""
    x, y = poses[..., 0], poses[..., 1]
    same = np.where(group[:, None] == group[None, :], np.inf, 0.0)
    robots = np.full(x.shape, np.inf)
    if np.isfinite(same).any():
        d2 = (x[:, :, None] - x[:, None, :]) ** 2 + (y[:, :, None] - y[:, None, :]) ** 2 + same
        robots = np.sqrt(d2.min(-1)) - d_min
    obs = np.full(x.shape, np.inf)
    if obstacles.shape[1]:
        obs = (np.sqrt((x[:, :, None] - obstacles[:, None, :, 0]) ** 2 + (y[:, :, None] - obstacles[:, None, :, 1]) ** 2)
               - obstacles[:, None, :, 2] - d_safe).min(-1)
    return robots, obs


@given(st.integers(0, 2**31 - 1), st.integers(1, 3), st.integers(1, 9), st.integers(0, 5), st.integers(1, 4))
def test_compiled_margins_equal_the_numpy_formula_bit_for_bit(seed, batch, n, n_obs, steps):
    from formctl._kernels import accumulate_smallest_margins

    rng = np.random.default_rng(seed)
    group = np.sort(rng.integers(0, 3, n))
    obstacles = np.concatenate([rng.uniform(-5, 5, (batch, n_obs, 2)), rng.uniform(0.1, 1.0, (batch, n_obs, 1))], -1)
    robots, obs = np.full((batch, n), np.inf), np.full((batch, n), np.inf)
    ref_r, ref_o = robots.copy(), obs.copy()
    counted_r, counted_o = robots.copy(), obs.copy()
    contacts, ref_contacts = np.zeros((batch, n), dtype=np.int64), np.zeros((batch, n), dtype=np.int64)
    for _ in range(steps):  # a running minimum over predicted steps, as in the shield's rollout
        poses = rng.uniform(-5, 5, (batch, n, 3))
        accumulate_smallest_margins(poses[..., 0], poses[..., 1], group, obstacles, 0.3, 0.25, robots, obs)
        accumulate_smallest_margins(poses[..., 0], poses[..., 1], group, obstacles, 0.3, 0.25, counted_r, counted_o,
                                    contacts, -0.1)
        r, o = _margins_reference(poses, group, obstacles, 0.3, 0.25)
        ref_r, ref_o = np.minimum(ref_r, r), np.minimum(ref_o, o)
        ref_contacts += (r < 0).astype(np.int64) + (o < -0.1)  # a touching robot, a touched obstacle: one each
        np.testing.assert_array_equal(robots, ref_r)
        np.testing.assert_array_equal(obs, ref_o)
        np.testing.assert_array_equal(counted_r, ref_r)  # counting does not change the margins
        np.testing.assert_array_equal(counted_o, ref_o)
        np.testing.assert_array_equal(contacts, ref_contacts)
    poses[0, 0, 0] = np.nan  # a NaN pose propagates as through np.minimum
    accumulate_smallest_margins(poses[..., 0], poses[..., 1], group, obstacles, 0.3, 0.25, robots, obs)
    r, o = _margins_reference(poses, group, obstacles, 0.3, 0.25)
    np.testing.assert_array_equal(robots, np.minimum(ref_r, r))
    np.testing.assert_array_equal(obs, np.minimum(ref_o, o))
    with pytest.raises(ValueError, match="C-contiguous float64"):
        accumulate_smallest_margins(poses[..., 0], poses[..., 1], group, obstacles, 0.3, 0.25, robots.astype(np.float32), obs)
    with pytest.raises(ValueError, match="contacts must be a C-contiguous int64"):
        accumulate_smallest_margins(poses[..., 0], poses[..., 1], group, obstacles, 0.3, 0.25, robots, obs,
                                    contacts.astype(np.int32))


def _contact_steps(margin_after_first: float, v_backup: float, dt: float, steps: int, touch: float) -> int:
    """Closed form: steps of a straight-line backup prediction whose obstacle margin is below ``touch``."""
    return sum(margin_after_first - v_backup * dt * k < touch for k in range(steps + 1))


@given(st.floats(0.0, 1.3), st.floats(0.05, 0.95), st.floats(-0.5, -0.01))
def test_shield_offers_a_faded_braking_residual_at_full_weight_where_the_guidance_will_touch(gap, faded, brake):
    # Robot 0 drives at an obstacle at 0.3 m/s and the guidance (the backup) keeps doing so for
    # 4 s (1.26 m: never past the obstacle's centre); the base gate fades the braking residual
    # to `faded`. Offered at full weight, it is taken exactly where its one step predicts fewer
    # contact-steps (edge within robot_radius) than the faded step; a residual towards the
    # obstacle is never raised.
    world, poses = _lone_robot_at_obstacle(gap)
    group = world.formations.group
    v_g = 0.3
    u_g, u_res = np.zeros((1, world.n_robots, 2)), np.zeros((1, world.n_robots, 2))
    u_g[0, 0, 0], u_res[0, 0, 0] = v_g, brake
    touch, steps = world.robot_radius - world.d_safe, round(4.0 / world.dt)
    for v in (v_g, v_g + brake, v_g + faded * brake):  # no margin on a boundary of the count
        assume(all(abs(gap - v * world.dt - v_g * world.dt * k - touch) > 1e-6 for k in range(steps + 1)))
    alone, full, lowered = (_contact_steps(gap - v * world.dt, v_g, world.dt, steps, touch)
                            for v in (v_g, v_g + brake, v_g + faded * brake))

    class Faded:
        def gate(self, poses, world):
            return np.full(poses.shape[:2], faded)

    shield = ClearanceShieldGate(Faded(), backup=_Hold(u_g))
    lam = shield.gate_actions(poses, world, u_g, u_res)
    np.testing.assert_array_equal(lam[0, group == 0], 1.0 if alone > 0 and full < lowered else faded)
    assert np.all(lam[0, group != 0] == faded)  # no residual there: nothing to raise or cut
    off = ClearanceShieldGate(Faded(), backup=_Hold(u_g), full_weight=False).gate_actions(poses, world, u_g, u_res)
    assert np.all(off == faded)
    assert np.all(ClearanceShieldGate(Faded()).gate_actions(poses, world, u_g, u_res) == faded)  # no backup: off
    toward = shield.gate_actions(poses, world, u_g, -u_res)
    assert toward[0, 0] in (0.0, faded)


class _BacksOffWhenDeep:
    """A stateless backup law that stands still, and reverses at 1 m/s once a robot is more than 0.05 m deeper than touching."""

    stateless = True
    name = "backs-off-when-deep"

    def reset(self, world, poses):
        return None

    def command(self, poses, world, state):
        obs, _ = ProximityFadeGate.margins(poses, world)
        out = np.zeros(poses.shape[:2] + (2,))
        out[..., 0] = np.where(obs.min(-1) < world.robot_radius - world.d_safe - 0.05, -1.0, 0.0)
        return out, None


@pytest.mark.parametrize("push,fewer", [(0.2, True), (0.05, False), (-0.2, True)])
def test_shield_keeps_a_residual_that_touches_deeper_but_for_fewer_steps_where_the_guidance_touches(push, fewer):
    # Robot 0 touches an obstacle 0.02 m deeper than contact (its edge within robot_radius) and
    # the guidance stands still there: 21 predicted contact-steps. A push of 0.2 m/s for one step
    # takes it 0.04 m deeper, where the backup law backs off: one contact-step, although its
    # smallest margin is lower, so only the contact-step rule keeps it. A push of 0.05 m/s is
    # deeper and as long: cut either way. Backing off (-0.2) is kept by either rule.
    world, poses = _lone_robot_at_obstacle(WORLD.robot_radius - WORLD.d_safe - 0.02)
    group = world.formations.group
    u_g, u_res = np.zeros((1, world.n_robots, 2)), np.zeros((1, world.n_robots, 2))
    u_res[0, 0, 0] = push
    backup = _BacksOffWhenDeep()
    kept = ClearanceShieldGate(ConstantGate(1.0), backup=backup).gate_actions(poses, world, u_g, u_res)
    plain = ClearanceShieldGate(ConstantGate(1.0), backup=backup, fewer_contacts=False).gate_actions(
        poses, world, u_g, u_res)
    assert np.all(kept[0, group == 0] == (1.0 if fewer else 0.0))
    assert np.all(plain[0, group == 0] == (1.0 if push < 0 else 0.0))
    assert np.all(kept[0, group != 0] == 1.0) and np.all(plain[0, group != 0] == 1.0)
