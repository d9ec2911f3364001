import os

import numpy as np
import pytest
from hypothesis import settings

# CI draws the same examples on every run (a landing is judged on a reproducible run); the dev
# profile draws new ones each run, which is where edge cases are found and then pinned with
# @example (as in tests/test_safety_filter.py).
settings.register_profile("ci", max_examples=50, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=30, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
