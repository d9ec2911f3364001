"""The consolidated control step reproduces the rollouts recorded before it existed.

`tests/golden/rollouts.npz` was written by `tests/golden/record.py` from the code in which the
step was written out separately in `simulate`, the training environment and the linearisation.
On the machine signature it was recorded with (numpy version and SIMD features) every array must
be identical bit for bit; elsewhere transcendental functions may round differently, so the
comparison falls back to 1e-9 m over these short horizons.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
import record  # noqa: E402

GOLDEN = np.load(record.GOLDEN)
EXACT = str(GOLDEN["__machine__"]) == record.machine_signature()


def _compare(prefix: str, arrays: dict[str, np.ndarray]) -> None:
    expected = sorted(k[len(prefix):] for k in GOLDEN.files if k.startswith(prefix))
    assert sorted(arrays) == expected
    for key, got in arrays.items():
        want = GOLDEN[prefix + key]
        if EXACT or want.dtype.kind in "biu":
            np.testing.assert_array_equal(got, want, err_msg=f"{prefix}{key}")
        else:
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=f"{prefix}{key}")


@pytest.mark.parametrize("name", sorted(record.simulate_cases()))
def test_simulate_matches_golden(name):
    if not any(k.startswith(f"sim:{name}/") for k in GOLDEN.files):
        pytest.skip(f"{name} was not recorded")
    _compare(f"sim:{name}/", record.run_simulate(name))


def test_training_env_matches_golden():
    pytest.importorskip("gymnasium")
    _compare("env/", record.run_env())


def test_step_jacobians_match_golden():
    _compare("jac/", record.run_jacobians())
