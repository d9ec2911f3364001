"""Golden closed-loop rollouts: the reference that `tests/test_golden.py` compares against.

Recorded once, before the control step was consolidated into `Pipeline.step`, with::

    .venv/bin/python tests/golden/record.py

Re-record only when a change of numbers is intended, and say so in the commit; ``record.py CASE ...``
re-records only the named simulate cases. Re-recorded so far: the ``nmpc-central-safe`` case, three
times: after the NMPC law was rewritten (multiple shooting for fatrop, joint virtual-structure
reference); when body problems on which no constraint binds took their closed-form optimum instead
of fatrop's (equal to the solver's tolerance, 1e-4); and when that closed form was compiled (sums in
another order: 9e-15 m). Every other case is still the original recording. Every case runs
the public entry points (`simulate`, `FormationVecEnv`, `pipeline_step_jacobians`), so the same
function produces the arrays before and after a refactor.
"""

from __future__ import annotations

import platform
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
GOLDEN = HERE / "rollouts.npz"
#: The TD3 policy the torch cases were recorded with: the first shipped one, kept by file when the
#: shipped policies were retrained on the scenario families.
TD3_V1 = str(HERE.parents[1] / "formctl" / "policies" / "v1" / "residual_td3.pt")


def machine_signature() -> str:
    """What must match for exact (bit-for-bit) comparison: numpy's SIMD dispatch and the platform."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as feats
    except ImportError:  # pragma: no cover - older numpy layout
        from numpy.core._multiarray_umath import __cpu_features__ as feats
    on = ",".join(sorted(k for k, v in feats.items() if v))
    return f"{platform.machine()}|numpy {np.__version__}|{on}"


def _world():
    from formctl.generators import paper_scenario, random_scenario
    from formctl.world import build_world

    return build_world([paper_scenario(), random_scenario(11), random_scenario(12)])


def simulate_cases() -> dict[str, dict]:
    """Name -> (PipelineSpec keyword arguments, horizon)."""
    cases = {
        "paper-state-noise": (dict(guidance="paper", projection="state", noise=True), 120),
        "paper-random-res": (dict(guidance="paper", controller="random", projection="state"), 120),
        "virtual-central-safe-noise": (dict(guidance="virtual", filter="central", projection="safe-state", noise=True), 120),
        "paper-decentral-control": (dict(guidance="paper", filter="decentral", projection="control", noise=True), 120),
        "nmpc-central-safe": (dict(guidance="nmpc", filter="central", projection="safe-state"), 25),
    }
    try:
        import torch  # noqa: F401

        cases["paper-td3-central-safe-noise"] = (
            dict(guidance="paper", controller=TD3_V1, filter="central", projection="safe-state", noise=True), 120
        )
        cases["paper-td3-nogate-state"] = (dict(guidance="paper", controller=TD3_V1, gate="none"), 80)
    except ModuleNotFoundError:
        pass
    return cases


def run_simulate(name: str) -> dict[str, np.ndarray]:
    """The arrays of one simulate case."""
    from formctl.builder import PipelineSpec, build_pipeline
    from formctl.simulator import make_rngs, simulate

    kwargs, horizon = simulate_cases()[name]
    roll = simulate(
        _world(), build_pipeline(PipelineSpec(**kwargs)), rng=make_rngs([3, 4, 5]), horizon=horizon, record_stages=True
    )
    out = {"poses": roll.poses, "controls": roll.controls, "steps": roll.steps, "reward": roll.reward,
           "formation_error": roll.formation_error, "collisions": roll.collisions,
           "safety_violations": roll.safety_violations, "fallbacks": roll.filter_fallbacks}
    out.update({f"stage_{k}": v for k, v in roll.stages.items()})
    return out


def run_env() -> dict[str, np.ndarray]:
    """A `FormationVecEnv` (paper guidance, noise, central filter) under fixed random actions."""
    from formctl.generators import random_scenario
    from formctl.rl.env import EnvConfig, FormationVecEnv

    env = FormationVecEnv(EnvConfig(noise=True, filter="central", projection="safe-state"),
                          [random_scenario(21), random_scenario(22)], [1, 2])
    rng = np.random.default_rng(9)
    obs, rew, term = [env.observe()], [], []
    for _ in range(60):
        res = env.step(rng.uniform(-1, 1, (2, env.n_robots, 2)))
        obs.append(res.obs)
        rew.append(res.reward)
        term.append(res.terminated)
    return {"obs": np.array(obs), "reward": np.array(rew), "terminated": np.array(term), "poses": env.poses}


def run_jacobians() -> dict[str, np.ndarray]:
    """`pipeline_step_jacobians` of the paper law and of the virtual structure under the central filter."""
    from formctl.analysis.linear import pipeline_step_jacobians
    from formctl.builder import PipelineSpec, build_pipeline
    from formctl.generators import paper_scenario
    from formctl.world import build_world

    world = build_world(paper_scenario())
    out = {}
    for tag, spec in (("paper", PipelineSpec()), ("virtual", PipelineSpec(guidance="virtual", filter="central",
                                                                          projection="safe-state"))):
        a, b, x = pipeline_step_jacobians(world, build_pipeline(spec), warmup=5)
        out.update({f"{tag}_A": a, f"{tag}_B": b, f"{tag}_x": x})
    return out


def record_all() -> dict[str, np.ndarray]:
    """Every golden array, flat keys ``case/array``."""
    flat: dict[str, np.ndarray] = {}
    for name in simulate_cases():
        flat.update({f"sim:{name}/{k}": v for k, v in run_simulate(name).items()})
    flat.update({f"env/{k}": v for k, v in run_env().items()})
    flat.update({f"jac/{k}": v for k, v in run_jacobians().items()})
    return flat


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parents[1]))
    if len(sys.argv) > 1:  # re-record only the named simulate cases, keep every other array as it is
        with np.load(GOLDEN) as old:
            arrays = {k: old[k] for k in old.files if k != "__machine__"}
        for name in sys.argv[1:]:
            arrays = {k: v for k, v in arrays.items() if not k.startswith(f"sim:{name}/")}
            arrays.update({f"sim:{name}/{k}": v for k, v in run_simulate(name).items()})
    else:
        arrays = record_all()
    np.savez_compressed(GOLDEN, __machine__=np.array(machine_signature()), **arrays)
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size / 1e6:.2f} MB, {len(arrays)} arrays)")
