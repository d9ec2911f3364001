"""External clients of the environments (issue 14): Stable-Baselines3 and PettingZoo's seed test."""

import subprocess
import sys
import warnings
from pathlib import Path

import pytest

pytest.importorskip("gymnasium")
ROOT = Path(__file__).resolve().parents[1]


def test_pettingzoo_parallel_seed_test_passes():
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_seed_test

    from formctl.rl.env import MultiFormationParallelEnv

    parallel_seed_test(lambda: MultiFormationParallelEnv(), num_cycles=10)


def test_sb3_check_env_passes_on_the_registered_environment():
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3.common.env_checker import check_env

    import formctl  # noqa: F401  (registration on import)

    env = gym.make("formctl/MultiFormation-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # SB3's advice on the (robots, features) observation shape
        check_env(env.unwrapped, warn=True)
    env.close()


def test_sb3_td3_example_trains_and_evaluates_a_short_run():
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("torch")
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "sb3_td3.py"), "120"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "TD3 after 120 steps: episode reward" in proc.stdout
