"""Train Stable-Baselines3's TD3 on formctl's Gymnasium environment, then evaluate it.

    python examples/sb3_td3.py [STEPS]      # default 300 environment steps (a smoke run, ~30 s)

The environment is found the way Gymnasium users expect: ``import formctl`` registers
``formctl/MultiFormation-v0`` (one observation row and one action row per robot; actions are
residuals in [-1, 1] added to the guidance law, see docs/rl.md). Stable-Baselines3 is optional
(``pip install stable-baselines3``; install the CPU torch first, as the README says, or pip
pulls a CUDA build); without it this example says so and exits 0.
"""

import sys

import gymnasium as gym

import formctl  # noqa: F401  (registers formctl/MultiFormation-v0)

try:
    from stable_baselines3 import TD3
    from stable_baselines3.common.env_checker import check_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
except ImportError:
    print("stable-baselines3 is not installed: pip install stable-baselines3 (skipping)")
    sys.exit(0)


def main(steps: int = 300) -> None:
    env = gym.make("formctl/MultiFormation-v0", max_episode_steps=200)
    check_env(env.unwrapped)  # the Gymnasium API as SB3 expects it (it notes the (robots, features) observation shape)
    model = TD3("MlpPolicy", env, learning_starts=min(100, steps // 2), train_freq=10, gradient_steps=10,
                policy_kwargs={"net_arch": [64, 64]}, seed=0, verbose=0)
    model.learn(total_timesteps=steps)
    mean, std = evaluate_policy(model, Monitor(env), n_eval_episodes=1, deterministic=True)
    print(f"TD3 after {steps} steps: episode reward {mean:.1f} +- {std:.1f}")
    env.close()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
