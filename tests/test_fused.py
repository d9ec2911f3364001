"""The fused fast path of `Pipeline.step` (formctl.fused) against the staged numpy reference."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from formctl._fused_kernels import _safe_fractions_env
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


# the filtered pipelines the fused path covers (the filter runs through its own object between the passes)
FILTERED = {
    "central-batched": dict(filter="central", solver="batched"),
    "central-daqp": dict(filter="central"),
    "decentral": dict(filter="decentral"),
}


def _random_poses(world, rng, spread):
    poses = world.start.copy()
    poses[..., :2] += rng.normal(0.0, spread, poses.shape[:2] + (2,))
    poses[..., 2] = rng.uniform(-np.pi, np.pi, poses.shape[:2])
    return poses


def _assert_same_record(a, b, atol):
    """Guidance, proposal, filter output, applied controls and the filter's result of two steps."""
    for name in ("u_guide", "u_proposed", "controls"):
        np.testing.assert_allclose(getattr(a.record, name), getattr(b.record, name), rtol=0, atol=atol, err_msg=name)
    assert (a.record.u_filtered is None) == (b.record.u_filtered is None)
    assert (a.record.filter is None) == (b.record.filter is None)
    if b.record.filter is not None:
        np.testing.assert_allclose(a.record.u_filtered, b.record.u_filtered, rtol=0, atol=atol)
        fa, fb = a.record.filter, b.record.filter
        np.testing.assert_allclose(fa.controls, fb.controls, rtol=0, atol=atol)
        for name in ("solved", "fallback", "active"):
            np.testing.assert_array_equal(getattr(fa, name), getattr(fb, name), err_msg=name)
        np.testing.assert_allclose(fa.slack, fb.slack, rtol=0, atol=atol)


def _assert_metrics_of(a, b, world, w, atol):
    """The fused step's metrics equal `step_metrics` of the staged step's poses and controls."""
    want = step_metrics(b.poses, b.record.controls, world, w)
    for name in ("pair_collisions", "contacts", "margin", "group", "at_goal"):
        np.testing.assert_array_equal(getattr(a.metrics, name), getattr(want, name), err_msg=name)
    for name in ("rms", "goal_dist", "reward"):
        np.testing.assert_allclose(getattr(a.metrics, name), getattr(want, name), rtol=0, atol=atol, err_msg=name)


@pytest.mark.parametrize("projection", ["state", "off"])
def test_fused_step_equals_the_reference_step(projection):
    """From the same random states: next poses, guidance, applied controls and every metric (1e-12)."""
    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(7)])
    fused, ref = _pair(projection=projection)
    assert fusable(fused, world)
    rng = np.random.default_rng(1)
    w = RewardWeights()
    for _ in range(5):
        poses = _random_poses(world, rng, 0.4)
        a = fused.step(poses, world, None, weights=w)
        b = ref.step(poses, world, None, weights=w)
        assert "fused" in a.record.timings and "fused" not in b.record.timings and b.metrics is None
        _assert_close_poses(a.poses, b.poses, 1e-12)
        _assert_same_record(a, b, 1e-12)
        _assert_metrics_of(a, b, world, w, 1e-12)


@pytest.mark.parametrize("projection", ["state", "safe-state", "off"])
@pytest.mark.parametrize("filt", [None, *FILTERED], ids=str)
def test_fused_filtered_step_equals_the_reference_step(filt, projection):
    """With a filter and/or the safe-state projection, from crowded random states (robots inside
    each other's margins, so the filter solves QPs, falls back and steers, and the projection
    shortens steps): poses, every stage of the record, the filter's result and the metrics (1e-10)."""
    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(7)])
    fused, ref = _pair(projection=projection, **FILTERED.get(filt, {}))
    assert fusable(fused, world)
    rng = np.random.default_rng(2)
    w = RewardWeights()
    seen_qp = seen_short = 0
    for spread in (0.05, 0.2, 0.4, 0.8):
        poses = _random_poses(world, rng, spread)
        fused.reset(world, poses)
        ref.reset(world, poses)
        a = fused.step(poses, world, None, weights=w)
        b = ref.step(poses, world, None, weights=w)
        assert "fused" in a.record.timings and ("filter" in a.record.timings) == (filt is not None)
        _assert_close_poses(a.poses, b.poses, 1e-10)
        _assert_same_record(a, b, 1e-10)
        _assert_metrics_of(a, b, world, w, 1e-10)
        if filt is not None:
            seen_qp += int((np.abs(b.record.u_filtered[..., 0] - np.clip(b.record.u_proposed[..., 0], -world.v_max,
                                                                         world.v_max)) > 1e-6).sum())
        if projection == "safe-state":
            moved = ref.advance(poses, b.record.controls, world, None)
            plain = dataclasses.replace(ref, projection=build_pipeline(PipelineSpec()).projection)
            seen_short += int((np.abs(moved - plain.advance(poses, b.record.controls, world, None)) > 1e-9).sum())
    assert filt is None or seen_qp, "the filter changed no speed: the case is too easy"
    assert projection != "safe-state" or seen_short, "the safe-state projection shortened no step"


@settings(max_examples=25, deadline=None)
@given(seeds=st.lists(st.integers(0, 10_000), min_size=1, max_size=6), spread=st.floats(0.0, 0.8),
       filt=st.sampled_from([None, "central-batched", "decentral"]), projection=st.sampled_from(["state", "safe-state"]))
def test_fused_step_equals_the_reference_on_random_scenarios(seeds, spread, filt, projection):
    """Random scenarios and states: one fused step equals the staged one (poses, record, metrics to 1e-10)."""
    world = build_world([random_scenario(s) for s in seeds])
    fused, ref = _pair(projection=projection, **FILTERED.get(filt, {}))
    poses = _random_poses(world, np.random.default_rng(seeds[0]), spread)
    w = RewardWeights()
    a = fused.step(poses, world, None, weights=w)
    b = ref.step(poses, world, None, weights=w)
    _assert_close_poses(a.poses, b.poses, 1e-10)
    _assert_same_record(a, b, 1e-10)
    _assert_metrics_of(a, b, world, w, 1e-10)


@pytest.mark.parametrize("stages", [dict(projection="state"), dict(projection="off"),
                                    dict(projection="safe-state"), dict(filter="central", solver="batched"),
                                    dict(filter="central", solver="batched", projection="safe-state")],
                         ids=["state", "off", "safe-state", "central-batched", "central-batched-safe-state"])
@pytest.mark.parametrize("cfgs", [[paper_scenario()], [grid_crossing(0, 12)]], ids=["paper", "grid-12-formations"])
def test_fused_rollout_equals_the_reference_rollout(cfgs, stages):
    """Whole episodes (a few hundred steps allowed): poses, controls, every stage and every episode
    metric to 1e-9, with and without the filter and the safe-state projection."""
    world = build_world(cfgs)
    fused, ref = _pair(**stages)
    assert fusable(fused, world)
    a = simulate(world, fused, horizon=300, record_stages=True)
    b = simulate(world, ref, horizon=300, record_stages=True)
    assert (a.steps == b.steps).all() and (a.success == b.success).all() and a.steps.min() >= 100
    np.testing.assert_allclose(a.stages["u_proposed"], b.stages["u_proposed"], rtol=0, atol=1e-9)
    for name in ("filter_fallbacks", "filter_unsolved"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_allclose(a.filter_slack, b.filter_slack, rtol=0, atol=1e-9)
    assert len(a.filter_time) == len(b.filter_time)
    _assert_close_poses(a.poses, b.poses, 1e-9)
    np.testing.assert_allclose(a.controls, b.controls, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.stages["u_guide"], b.stages["u_guide"], rtol=0, atol=1e-9)
    for name in ("collisions", "safety_violations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in ("formation_error", "reward", "control_effort"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("stages", [{}, dict(filter="central", solver="batched", projection="safe-state")],
                         ids=["state", "central-batched-safe-state"])
def test_fused_random_worlds_agree_until_rounding_is_amplified(stages):
    """Random worlds: 100 steps to 1e-8, and the same episode outcomes over the whole horizon (robots
    that creep near a goal amplify last-bit differences of atan2 later on, as any change of libm would;
    by step 100 that reached 2e-9 rad on a CPU without AVX-512)."""
    world = build_world([random_scenario(s) for s in range(16)])
    fused, ref = _pair(**stages)
    a = simulate(world, fused, horizon=250)
    b = simulate(world, ref, horizon=250)
    _assert_close_poses(a.poses[:, :101], b.poses[:, :101], 1e-8)
    assert (a.steps == b.steps).all() and (a.success == b.success).all()
    assert (a.collisions == b.collisions).all()


def test_fused_path_only_for_the_known_stages():
    world = build_world([paper_scenario()])
    for spec in (dict(noise=True), dict(controller="random"), dict(guidance="virtual"), dict(projection="control"),
                 dict(filter="central", noise=True)):
        pipe = build_pipeline(PipelineSpec(**spec))
        assert not fusable(pipe, world), spec
        res = pipe.step(world.start, world, pipe.reset(world, world.start), np.random.default_rng(0))
        assert "fused" not in res.record.timings
    for spec in (dict(), dict(filter="central"), dict(filter="central", solver="batched", projection="safe-state"),
                 dict(filter="decentral", projection="off"), dict(projection="safe-state")):
        pipe = build_pipeline(PipelineSpec(**spec))
        assert fusable(pipe, world), spec
        assert "fused" in pipe.step(world.start, world, None).record.timings
    # a filter of another kind takes the staged path (only formctl's CBF filters are fused)
    pipe = build_pipeline(PipelineSpec(filter="central"))
    other = dataclasses.replace(pipe, safety_filter=_Passthrough())
    assert not fusable(other, world)
    assert "fused" not in other.step(world.start, world, None).record.timings
    # a residual or a replaced plant always takes the staged path
    pipe = build_pipeline(PipelineSpec())
    res = pipe.step(world.start, world, None, residual=np.zeros(world.start.shape[:2] + (2,)))
    assert "fused" not in res.record.timings


class _Passthrough:
    """A `SafetyFilter` of the user's own kind."""

    name = "passthrough"

    def filter(self, poses, controls, world):
        from formctl.pipeline import FilterResult

        b = poses.shape[0]
        return FilterResult(controls, np.ones(b, bool), np.zeros(b, bool), np.zeros(b), np.zeros(b, int), 0.0)


@njit(cache=False)
def _fused_fractions(x, y, sx, sy, obs, ws, safe, starts, counts, beta):  # pragma: no cover - compiled
    """`_safe_fractions_env` of every environment."""
    n, nm = x.shape[1], starts.shape[0]
    reach, t0, t1, t2, t3 = np.empty(n), np.empty(nm), np.empty(nm), np.empty(nm), np.empty(nm)
    for b in range(x.shape[0]):
        _safe_fractions_env(x[b], y[b], sx[b], sy[b], obs[b], ws, safe, starts, counts, beta[b], reach, t0, t1, t2, t3)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), spread=st.sampled_from([0.0, 0.1, 0.4, 1.5, 3.0]), alpha=st.sampled_from([0.3, 0.8, 1.0]),
       buffer=st.sampled_from([0.0, 0.03, 0.3]), workspace=st.booleans())
def test_fused_safe_fractions_equal_the_projection_kernels_bit_for_bit(seed, spread, alpha, buffer, workspace):
    """The fused advance's safe fractions (squared-distance skips, each pair visited once) equal those
    of `safe_fraction_kernel` + `uniform_group_kernel`, the staged projection's, bit for bit."""
    from formctl.kabsch import kabsch_align
    from formctl.safety._block_kernels import safe_fraction_kernel, uniform_group_kernel

    world = build_world([paper_scenario()] + [random_scenario(s) for s in range(7)])
    fs = world.formations
    poses = _random_poses(world, np.random.default_rng(seed), spread)
    step = alpha * (kabsch_align(poses, fs).slots - poses[..., :2])
    x, y = np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1])
    sx, sy = np.ascontiguousarray(step[..., 0]), np.ascontiguousarray(step[..., 1])
    starts, counts = fs.starts.astype(np.int64), fs.counts.astype(np.int64)
    d_pair, d_obs, d_group = world.d_min + buffer, world.d_safe + buffer, world.d_group + buffer
    want = np.empty(x.shape)
    safe_fraction_kernel(x, y, sx, sy, world.obstacles, world.workspace, d_pair, d_obs, world.robot_radius, workspace,
                         want)
    uniform_group_kernel(x, y, sx, sy, starts, counts, d_group, want)
    got = np.empty(x.shape)
    _fused_fractions(x, y, sx, sy, world.obstacles, world.workspace,
                    np.array([d_pair, d_obs, world.robot_radius, float(workspace), d_group]), starts, counts, got)
    np.testing.assert_array_equal(got, want)
