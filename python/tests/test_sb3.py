"""Stable Baselines3's own checker, where stable-baselines3 is installed (it needs torch, which
the test environment leaves out: about 3 GB)."""

import warnings

import gymnasium as gym
import pytest

from coin_gym import env_id

sb3_env_checker = pytest.importorskip(
    "stable_baselines3.common.env_checker", reason="stable-baselines3 is not installed (it needs torch)"
)


@pytest.mark.parametrize("obs", ["grid", "list", "top_view"])
def test_stable_baselines3_check_env_passes_with_byte_strings(obs):
    env = gym.make(env_id(f"{obs}:cardinals:pickup_color"), strings="bytes")
    with warnings.catch_warnings(record=True):
        sb3_env_checker.check_env(env, warn=True)


@pytest.mark.parametrize("obs", ["grid", "list", "top_view"])
def test_stable_baselines3_ppo_learns_through_the_env_for_a_few_updates(obs):
    from stable_baselines3 import PPO

    env = gym.make(env_id(f"{obs}:cardinals:go_to"), strings="bytes")
    model = PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps == 256
