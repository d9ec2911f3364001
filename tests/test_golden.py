"""The consolidated control step reproduces the rollouts recorded before it existed.

`tests/golden/rollouts.npz` was written by `tests/golden/record.py` from the code in which the
step was written out separately in `simulate`, the training environment and the linearisation.
On the machine signature it was recorded with (numpy version and SIMD features) every array must
be identical bit for bit; elsewhere transcendental functions may round differently, so the
comparison falls back to 1e-9 m over these short horizons. The cases with a torch policy are
the exception: torch's float32 kernels round differently with other vector units (a CPU without
AVX-512 changes the residual in its last bits, and in the ungated case one heading is already
0.027 rad apart at the second step), so off the recording machine they are checked over their
first step only, to float32 precision.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
import record  # noqa: E402

GOLDEN = np.load(record.GOLDEN)
EXACT = str(GOLDEN["__machine__"]) == record.machine_signature()


#: Steps compared off the recording machine for the cases whose residual is a torch policy.
TORCH_STEPS = 1


def _torch_case(name: str) -> bool:
    """The case's residual is a shipped torch policy (its spec names one)."""
    controller = str(record.simulate_cases()[name][0].get("controller") or "")
    return controller.startswith("residual-") or controller.endswith(".pt")


def _compare(prefix: str, arrays: dict[str, np.ndarray], first_steps: int | None = None) -> None:
    """Every array bit for bit on the recording machine, else to 1e-9 (or the first ``first_steps`` to 1e-5)."""
    expected = sorted(k[len(prefix):] for k in GOLDEN.files if k.startswith(prefix))
    assert sorted(arrays) == expected
    for key, got in arrays.items():
        want = GOLDEN[prefix + key]
        if first_steps is not None and not EXACT:
            if got.ndim < 3:  # per-episode figures: they depend on the whole rollout
                continue
            horizon = first_steps + 1 if key == "poses" else first_steps
            got, want = got[:, :horizon], want[:, :horizon]
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-5, err_msg=f"{prefix}{key}")  # float32 actor
        elif EXACT or want.dtype.kind in "biu":
            np.testing.assert_array_equal(got, want, err_msg=f"{prefix}{key}")
        else:
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=f"{prefix}{key}")


@pytest.mark.parametrize("name", sorted(record.simulate_cases()))
def test_simulate_matches_golden(name):
    if not any(k.startswith(f"sim:{name}/") for k in GOLDEN.files):
        pytest.skip(f"{name} was not recorded")
    _compare(f"sim:{name}/", record.run_simulate(name), TORCH_STEPS if _torch_case(name) else None)


def test_training_env_matches_golden():
    pytest.importorskip("gymnasium")
    _compare("env/", record.run_env())


def test_step_jacobians_match_golden():
    _compare("jac/", record.run_jacobians())
