"""The public `Controller` and `Pipeline.step`: one control step, the same numbers everywhere."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import formctl
from formctl.builder import PipelineSpec, build_pipeline
from formctl.correctors import RandomResidual
from formctl.errors import ConfigError, FormctlError, StateError
from formctl.generators import paper_scenario, random_scenario
from formctl.guidance import PotentialFieldGuidance, VirtualStructureGuidance
from formctl.pipeline import Pipeline
from formctl.simulator import simulate
from formctl.world import build_world


@pytest.fixture(scope="module")
def world():
    return build_world(paper_scenario())


@pytest.mark.parametrize(
    "guidance,filt", [("paper", None), ("paper", "central"), ("virtual", "central"), ("virtual", "decentral")]
)
def test_controller_reproduces_simulate(world, guidance, filt):
    """Fed the poses simulate recorded, the controller returns the controls simulate applied (bit for
    bit on the staged path, which the controller runs; to 1e-12 against the fused path of
    `formctl.fused`, which simulate takes for the paper law without a filter)."""
    spec = PipelineSpec(guidance=guidance, filter=filt or "none", projection="off")
    pipe = build_pipeline(spec)
    pipe.fused = False
    roll = simulate(world, pipe, horizon=60)
    ctl = formctl.Controller(world, guidance=guidance, filter=filt)
    ctl.reset(roll.poses[0, 0])
    for k in range(roll.controls.shape[1]):
        np.testing.assert_array_equal(ctl(roll.poses[0, k]), roll.controls[0, k])
    fast = simulate(world, build_pipeline(spec), horizon=60)
    ctl.reset(fast.poses[0, 0])
    for k in range(fast.controls.shape[1]):
        np.testing.assert_allclose(ctl(fast.poses[0, k]), fast.controls[0, k], rtol=0, atol=1e-12)


def test_unbatched_and_batched_calls_agree():
    scen = [random_scenario(s) for s in (3, 4, 5)]
    batched = formctl.Controller(build_world(scen), guidance="virtual", filter="central")
    start = build_world(scen).start
    batched.reset(start)
    u_b = batched(start)
    assert u_b.shape == (3, start.shape[1], 2)
    for e, cfg in enumerate(scen):
        single = formctl.Controller(build_world(cfg), guidance="virtual", filter="central")
        single.reset(start[e])
        np.testing.assert_allclose(single(start[e]), u_b[e], atol=1e-12)


def test_one_environment_world_serves_a_batch(world):
    ctl = formctl.Controller(world, guidance="paper", filter="central")
    poses = np.repeat(world.start, 4, axis=0)
    ctl.reset(poses)
    u = ctl(poses)
    assert u.shape == (4, world.n_robots, 2)
    np.testing.assert_array_equal(u, np.repeat(u[:1], 4, axis=0))


@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.integers(0, 11))
def test_controls_are_within_bounds_for_any_nearby_pose(world, dx, dy, robot):
    ctl = formctl.Controller(world, guidance="paper", filter="central")
    poses = world.start[0].copy()
    ctl.reset(poses)
    poses[robot, :2] += [dx, dy]
    u = ctl(poses)
    assert np.all(np.abs(u[:, 0]) <= world.v_max) and np.all(np.abs(u[:, 1]) <= world.omega_max)


def test_stage_record_of_a_corrected_step(world):
    """``u_proposed = u_guide + lambda * u_res``; the applied controls are the filtered ones, clipped."""
    ctl = formctl.Controller(world, guidance="paper", corrector=RandomResidual(0.5, seed=1), filter="central")
    ctl.reset(world.start[0])
    ctl(world.start[0])
    rec = ctl.last
    np.testing.assert_allclose(rec.u_proposed, rec.u_guide + rec.lam[..., None] * rec.u_res)
    assert np.all((rec.lam >= 0.2) & (rec.lam <= 1.0))
    np.testing.assert_array_equal(rec.controls, np.clip(rec.u_filtered, -world.bounds, world.bounds))
    assert rec.filter is not None and rec.fallback.shape == (1,) and rec.active.shape == (1,)
    assert {"guidance", "corrector", "gate", "filter"} <= set(rec.timings)
    assert all(t >= 0 for t in rec.timings.values())


def test_pipeline_step_records_every_stage(world):
    pipe = Pipeline(PotentialFieldGuidance(), corrector=RandomResidual(0.3, seed=2))
    state = pipe.reset(world, world.start)
    res = pipe.step(world.start, world, state, np.random.default_rng(0))
    rec = res.record
    assert rec.lam.shape == (1, 12) and np.all(rec.lam == 1.0)  # no gate: lambda = 1
    assert rec.u_filtered is None and rec.filter is None and not rec.fallback.any()
    assert {"plant"} <= set(rec.timings) and "projection" not in rec.timings
    np.testing.assert_allclose(res.poses, formctl.dynamics.unicycle_step(world.start, rec.controls, world.dt))


def test_custom_stage_objects(world):
    class Half:
        name = "half"

        def residual(self, poses, world, u_guide):
            return -0.5 * u_guide

    ctl = formctl.Controller(world, guidance=VirtualStructureGuidance(), corrector=Half(), gate="none")
    ctl.reset(world.start[0])
    u = ctl(world.start[0])
    np.testing.assert_allclose(u, np.clip(0.5 * ctl.last.u_guide[0], -world.bounds, world.bounds))


def test_no_regret_controller_shields_only_without_a_filter(world):
    from formctl.safety.safeguard import ClearanceShieldGate, ProgressMonitorGate

    class Half:
        name = "half"

        def residual(self, poses, world, u_guide):
            return -0.5 * u_guide

    bare = formctl.Controller(world, corrector=Half(), gate="no-regret")
    assert isinstance(bare.pipeline.gate, ClearanceShieldGate) and bare.pipeline.gate.projection is None
    named = formctl.Controller(world, corrector="random", gate="no-regret", filter="central")
    own = formctl.Controller(world, corrector=Half(), gate="no-regret", filter=named.pipeline.safety_filter)
    for ctl in (named, own):
        assert isinstance(ctl.pipeline.gate, ProgressMonitorGate)
    bare.reset(world.start[0])
    bare(world.start[0])
    np.testing.assert_allclose(bare.last.u_proposed, bare.last.u_guide + bare.last.lam[..., None] * bare.last.u_res)


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(projection="state"), "projection"),
        (dict(projection="safe-state"), "projection"),
        (dict(filter="potato"), "filter"),
        (dict(guidance="potato"), "guidance"),
        (dict(corrector="no-such-policy"), "controller"),
        (dict(solver="daqp"), "solver"),
        (dict(gate="potato"), "gate"),
        (dict(corrector=object()), "corrector"),
        (dict(filter=object()), "filter"),
    ],
)
def test_bad_configuration_is_refused_naming_the_field(world, kwargs, field):
    with pytest.raises(ConfigError, match=field):
        formctl.Controller(world, **kwargs)


def test_bad_poses_raise_formctl_errors(world):
    ctl = formctl.Controller(world, guidance="virtual", filter="central")
    with pytest.raises(StateError, match="reset"):
        ctl(world.start[0])
    ctl.reset(world.start[0])
    bad = world.start[0].copy()
    bad[7, 1] = np.nan
    with pytest.raises(StateError, match="robot 7"):
        ctl(bad)
    bad[7, 1] = np.inf
    with pytest.raises(StateError, match="robot 7"):
        ctl(bad)
    with pytest.raises(StateError, match=r"\(12, 3\)"):
        ctl(world.start[0, :11])
    with pytest.raises(StateError, match="environments"):
        ctl(np.repeat(world.start, 2, axis=0))
    with pytest.raises(StateError, match="numeric"):
        ctl([["a"] * 3] * 12)
    assert issubclass(StateError, ValueError) and issubclass(StateError, FormctlError)


@pytest.mark.parametrize("name", ["paper", "virtual", "nmpc"])
def test_every_guidance_law_refuses_unbatched_or_nan_poses(world, name):
    law = build_pipeline(PipelineSpec(guidance=name)).guidance
    with pytest.raises(StateError, match="poses"):
        law.reset(world, world.start[0])
    state = law.reset(world, world.start)
    with pytest.raises(StateError, match="poses"):
        law.command(world.start[0], world, state)
    bad = world.start.copy()
    bad[0, 4, 2] = np.nan
    with pytest.raises(StateError, match="robot 4"):
        law.command(bad, world, state)


def test_world_must_be_a_world():
    with pytest.raises(ConfigError, match="world"):
        formctl.Controller({"dt": 0.2})


def test_dt_is_the_worlds(world):
    assert formctl.Controller(world).dt == world.dt == 0.2
