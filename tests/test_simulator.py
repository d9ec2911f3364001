import numpy as np
import pytest

from formctl.builder import PipelineSpec, build_pipeline
from formctl.correctors import RandomResidual
from formctl.dynamics import GaussianDisturbance, unicycle_step
from formctl.errors import StateError
from formctl.generators import paper_scenario, random_scenario
from formctl.guidance import PotentialFieldGuidance
from formctl.io import episode_world, load_episode, save_episode
from formctl.kabsch import KabschProjection
from formctl.metrics import episode_metrics
from formctl.pipeline import Pipeline, UnicyclePlant
from formctl.safety.gate import ResidualGate
from formctl.simulator import make_rngs, simulate
from formctl.world import build_world


@pytest.fixture(scope="module")
def world():
    return build_world([paper_scenario()] + [random_scenario(s) for s in range(5)])


def _noisy(projection=True, corrector=None):
    return Pipeline(
        PotentialFieldGuidance(),
        corrector=corrector,
        gate=ResidualGate() if corrector else None,
        plant=UnicyclePlant(GaussianDisturbance()),
        projection=KabschProjection(0.8) if projection else None,
    )


def test_seeded_runs_bit_for_bit(world):
    a = simulate(world, _noisy(corrector=RandomResidual(0.5, seed=3)), rng=np.random.default_rng(7), horizon=150)
    b = simulate(world, _noisy(corrector=RandomResidual(0.5, seed=3)), rng=np.random.default_rng(7), horizon=150)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.controls, b.controls)
    np.testing.assert_array_equal(a.reward, b.reward)
    c = simulate(world, _noisy(corrector=RandomResidual(0.5, seed=3)), rng=np.random.default_rng(8), horizon=150)
    assert not np.array_equal(a.poses, c.poses)


def test_episode_independent_of_batch_with_per_env_rngs(world):
    seeds = [10, 11, 12, 13, 14, 15]
    full = simulate(world, _noisy(), rng=make_rngs(seeds), horizon=120)
    alone = simulate(world.take([3]), _noisy(), rng=make_rngs([13]), horizon=120)
    k = alone.steps[0]
    assert full.steps[3] == k
    # Same noise stream; only BLAS summation order may differ with the batch size.
    np.testing.assert_allclose(full.poses[3, : k + 1], alone.poses[0, : k + 1], atol=1e-9, rtol=0)


def test_recorded_steps_satisfy_unicycle_without_noise_and_projection(world):
    pipe = Pipeline(PotentialFieldGuidance(), corrector=RandomResidual(1.0, seed=1), gate=ResidualGate())
    roll = simulate(world, pipe)
    for b in range(world.batch):
        k = roll.steps[b]
        p, u = roll.poses[b, : k + 1], roll.controls[b, :k]
        assert np.all(np.abs(u[..., 0]) <= world.v_max) and np.all(np.abs(u[..., 1]) <= world.omega_max)
        nxt = unicycle_step(p[:-1], u, world.dt)
        np.testing.assert_allclose(p[1:, ..., :2], nxt[..., :2], atol=1e-12, rtol=0)
        dth = np.angle(np.exp(1j * (p[1:, ..., 2] - nxt[..., 2])))
        np.testing.assert_allclose(dth, 0.0, atol=1e-12)


def test_metrics_recomputed_from_saved_episode(world, tmp_path):
    roll = simulate(world, _noisy(), rng=make_rngs(range(6)))
    for b in range(world.batch):
        k = roll.steps[b]
        f = tmp_path / f"e{b}.npz"
        save_episode(f, roll.poses[b, : k + 1], roll.controls[b, :k], world, env=b, alpha=0.8, seed=b)
        data = load_episode(f)
        again = episode_metrics(data["poses"], data["controls"], episode_world(data))
        ref = roll.episode(b)
        for key in ("success", "time_to_goal", "steps", "collisions", "safety_violations"):
            assert again[key] == ref[key], key
        for key in ("formation_error", "reward", "control_effort"):
            assert again[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12), key


def test_success_ends_episode_and_freezes(world):
    roll = simulate(world, _noisy(), rng=make_rngs(range(6)))
    assert roll.success.any()
    b = int(np.flatnonzero(roll.success)[0])
    k = roll.steps[b]
    assert roll.time_to_goal()[b] == pytest.approx(k * world.dt)
    # frozen after the end: later recorded poses repeat the last one, controls are zero
    np.testing.assert_array_equal(roll.poses[b, k:], np.broadcast_to(roll.poses[b, k], roll.poses[b, k:].shape))
    assert np.all(roll.controls[b, k:] == 0.0)
    assert not np.isnan(roll.time_to_goal()[b]) and np.isnan(roll.time_to_goal()[~roll.success]).all()


def test_collisions_counted_from_start():
    w = build_world(paper_scenario())
    start = w.start.copy()
    start[0, 1, :2] = start[0, 0, :2] + [0.1, 0.0]  # two robots overlap at k = 0
    roll = simulate(w, Pipeline(PotentialFieldGuidance()), start=start, horizon=1)
    assert roll.collisions[0] >= 1


def test_nan_is_refused_naming_robot():
    w = build_world(paper_scenario())
    start = w.start.copy()
    start[0, 4, 1] = np.nan
    with pytest.raises(StateError, match="robot 4"):
        simulate(w, Pipeline(PotentialFieldGuidance()), start=start)

    class Broken:
        name = "broken"

        def residual(self, poses, world, u):
            out = np.zeros_like(u)
            out[:, 7, 0] = np.nan
            return out

    with pytest.raises(StateError, match="robot 7"):
        simulate(w, Pipeline(PotentialFieldGuidance(), corrector=Broken()))


def test_builder_names_every_stage():
    p = build_pipeline(PipelineSpec(controller="random", noise=True, projection="off", gate="none"))
    d = p.describe()
    assert d["corrector"] == "random" and d["gate"] == "constant" and d["projection"] is None and d["disturbance"]
    assert p.alpha == 0.0


def test_random_residual_bounded_and_validated(world):
    from formctl.errors import ConfigError

    r = RandomResidual(0.3, seed=2).residual(world.start, world, np.zeros((world.batch, world.n_robots, 2)))
    assert np.all(np.abs(r) <= 0.3 * world.bounds) and np.abs(r).max() > 0.2 * world.bounds.min()
    with pytest.raises(ConfigError, match="bound: must be in"):
        RandomResidual(1.5)
