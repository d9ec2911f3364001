"""The residual corrector: bounds, pipeline use, safe checkpoint loading, shipped policies."""

import pickle

import numpy as np
import pytest
import torch

from formctl.builder import PipelineSpec, build_pipeline
from formctl.errors import CheckpointError
from formctl.generators import random_scenario
from formctl.rl.residual import (
    ResidualPolicy,
    load_corrector,
    load_shipped_ddpg,
    load_shipped_td3,
    load_shipped_td3_virtual,
    save_policy,
    shipped_path,
)
from formctl.rl.td3 import Actor
from formctl.simulator import simulate
from formctl.world import build_world


def _policy(scale=1.0, seed=0):
    torch.manual_seed(seed)
    actor = Actor(hidden=(16, 16))
    with torch.no_grad():
        actor.net[-1].weight.mul_(3000.0)  # make it saturate somewhere
    return ResidualPolicy(actor, scale, "test")


def test_residual_is_bounded_by_the_input_bounds():
    world = build_world([random_scenario(s) for s in range(4)])
    rng = np.random.default_rng(0)
    poses = world.start + rng.normal(0, 2, world.start.shape)
    for scale in (1.0, 0.3):
        r = _policy(scale).residual(poses, world, np.zeros((4, 12, 2)))
        assert r.shape == (4, 12, 2)
        assert np.all(np.abs(r) <= scale * world.bounds + 1e-12)
        assert np.abs(r).max() > 0.5 * scale * world.bounds.min()


def test_policy_file_round_trip_gives_identical_residuals(tmp_path):
    pol = _policy(0.5)
    path = tmp_path / "p.pt"
    save_policy(pol, path)
    again = load_corrector(path)
    world = build_world(random_scenario(7))
    np.testing.assert_array_equal(pol.residual(world.start, world, None), again.residual(world.start, world, None))
    assert again.residual_scale == 0.5


def test_builder_uses_a_checkpoint_path_and_the_simulator_runs_it(tmp_path):
    path = tmp_path / "p.pt"
    save_policy(_policy(0.3), path)
    pipe = build_pipeline(PipelineSpec(controller=str(path)))
    roll = simulate(build_world(random_scenario(3)), pipe, horizon=20, record_stages=True)
    lam = roll.stages["lam"]
    res = roll.stages["u_res"]
    assert np.all((lam >= 0.2) & (lam <= 1.0))
    np.testing.assert_allclose(roll.stages["u_proposed"], roll.stages["u_guide"] + lam[..., None] * res)


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_files_that_need_pickle_or_are_not_ours_are_refused(tmp_path):
    evil = tmp_path / "evil.pt"
    torch.save({"format": "formctl-residual-policy", "payload": _Evil()}, evil)
    with pytest.raises(CheckpointError, match="pickle"):
        load_corrector(evil)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not a formctl checkpoint"):
        load_corrector(foreign)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a zip at all")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_corrector(junk)
    with pytest.raises(CheckpointError, match="no such"):
        load_corrector(tmp_path / "missing.pt")
    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps({"format": "formctl-residual-policy"}))
    with pytest.raises(CheckpointError):
        load_corrector(plain)


def test_wrong_architecture_is_refused(tmp_path):
    path = tmp_path / "p.pt"
    d = _policy().to_dict()
    d["actor_kwargs"]["hidden"] = [8, 8]
    torch.save(d, path)
    with pytest.raises(CheckpointError, match="architecture"):
        load_corrector(path)


@pytest.mark.parametrize(
    "loader,algo", [(load_shipped_td3, "td3"), (load_shipped_ddpg, "ddpg"), (load_shipped_td3_virtual, "td3_virtual")]
)
def test_shipped_policies_load_weights_only_and_are_small(loader, algo):
    path = shipped_path(algo)
    assert path.stat().st_size < 500_000
    torch.load(path, weights_only=True)
    pol = loader()
    assert pol.name == f"residual-{algo.replace('_', '-')}" and pol.meta["algo"] == algo.split("_")[0]
    world = build_world(random_scenario(10_000))
    r = pol.residual(world.start, world, np.zeros((1, 12, 2)))
    assert r.shape == (1, 12, 2) and np.isfinite(r).all()


@pytest.mark.parametrize("algo", ["td3", "ddpg", "td3_virtual"])
def test_first_shipped_policies_still_load_by_file(algo):
    """The v1 policies (random scenarios only) stay in the package, load by path, and are not today's."""
    old, new = load_corrector(shipped_path(algo, "v1")), load_corrector(shipped_path(algo))
    assert old.meta["algo"] == new.meta["algo"] == algo.split("_")[0]
    world = build_world(random_scenario(10_001))
    r_old = old.residual(world.start, world, np.zeros((1, 12, 2)))
    r_new = new.residual(world.start, world, np.zeros((1, 12, 2)))
    assert np.isfinite(r_old).all() and not np.allclose(r_old, r_new)
    spec = PipelineSpec(controller=str(shipped_path(algo, "v1")))
    assert build_pipeline(spec).corrector.meta == old.meta
