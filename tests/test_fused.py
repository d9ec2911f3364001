"""The fused fast path of `Pipeline.step` (formctl.fused) against the staged numpy reference."""

import dataclasses

import numpy as np
import pytest

from formctl.builder import PipelineSpec, build_pipeline
from formctl.families import grid_crossing
from formctl.fused import fusable
from formctl.generators import paper_scenario, random_scenario
from formctl.metrics import RewardWeights, step_metrics
from formctl.simulator import simulate
from formctl.world import build_world


def _pair(**spec):
    pipe = build_pipeline(PipelineSpec(**spec))
    return pipe, dataclasses.replace(pipe, fused=False)


def _angle_gap(a, b):
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def _assert_close_poses(a, b, atol):
    np.testing.assert_allclose(a[..., :2], b[..., :2], rtol=0, atol=atol)
    assert _angle_gap(a[..., 2], b[..., 2]).max(initial=0.0) <= atol


@pytest.mark.parametrize("projection", ["state", "off"])
def test_fused_step_equals_the_reference_step(projection):
    """From the same random states: next poses, guidance, applied controls and every metric (1e-12)."""
    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(7)])
    fused, ref = _pair(projection=projection)
    assert fusable(fused, world)
    rng = np.random.default_rng(1)
    w = RewardWeights()
    for _ in range(5):
        poses = world.start.copy()
        poses[..., :2] += rng.normal(0.0, 0.4, poses.shape[:2] + (2,))
        poses[..., 2] = rng.uniform(-np.pi, np.pi, poses.shape[:2])
        a = fused.step(poses, world, None, weights=w)
        b = ref.step(poses, world, None, weights=w)
        assert "fused" in a.record.timings and "fused" not in b.record.timings and b.metrics is None
        _assert_close_poses(a.poses, b.poses, 1e-12)
        np.testing.assert_allclose(a.record.u_guide, b.record.u_guide, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.record.controls, b.record.controls, rtol=0, atol=1e-12)
        want = step_metrics(b.poses, b.record.controls, world, w)
        for name in ("pair_collisions", "contacts", "margin", "group", "at_goal"):
            np.testing.assert_array_equal(getattr(a.metrics, name), getattr(want, name), err_msg=name)
        for name in ("rms", "goal_dist", "reward"):
            np.testing.assert_allclose(getattr(a.metrics, name), getattr(want, name), rtol=0, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("projection", ["state", "off"])
@pytest.mark.parametrize("cfgs", [[paper_scenario()], [grid_crossing(0, 12)]], ids=["paper", "grid-12-formations"])
def test_fused_rollout_equals_the_reference_rollout(cfgs, projection):
    """Whole episodes (a few hundred steps allowed): poses, controls and every episode metric to 1e-9."""
    world = build_world(cfgs)
    fused, ref = _pair(projection=projection)
    a = simulate(world, fused, horizon=300, record_stages=True)
    b = simulate(world, ref, horizon=300, record_stages=True)
    assert (a.steps == b.steps).all() and (a.success == b.success).all() and a.steps.min() >= 100
    _assert_close_poses(a.poses, b.poses, 1e-9)
    np.testing.assert_allclose(a.controls, b.controls, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.stages["u_guide"], b.stages["u_guide"], rtol=0, atol=1e-9)
    for name in ("collisions", "safety_violations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in ("formation_error", "reward", "control_effort"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-9, err_msg=name)


def test_fused_random_worlds_agree_until_rounding_is_amplified():
    """Random worlds: 100 steps to 1e-9, and the same episode outcomes over the whole horizon (robots
    that creep near a goal amplify last-bit differences of atan2 later on, as any change of libm would)."""
    world = build_world([random_scenario(s) for s in range(16)])
    fused, ref = _pair()
    a = simulate(world, fused, horizon=250)
    b = simulate(world, ref, horizon=250)
    _assert_close_poses(a.poses[:, :101], b.poses[:, :101], 1e-9)
    assert (a.steps == b.steps).all() and (a.success == b.success).all()
    assert (a.collisions == b.collisions).all()


def test_fused_path_only_for_the_known_stages():
    world = build_world([paper_scenario()])
    for spec in (dict(noise=True), dict(filter="central"), dict(projection="safe-state"), dict(controller="random"),
                 dict(guidance="virtual")):
        pipe = build_pipeline(PipelineSpec(**spec))
        assert not fusable(pipe, world), spec
        res = pipe.step(world.start, world, pipe.reset(world, world.start), np.random.default_rng(0))
        assert "fused" not in res.record.timings
    pipe = build_pipeline(PipelineSpec())
    assert "fused" in pipe.step(world.start, world, None).record.timings
    # a residual or a replaced plant always takes the staged path
    res = pipe.step(world.start, world, None, residual=np.zeros(world.start.shape[:2] + (2,)))
    assert "fused" not in res.record.timings
