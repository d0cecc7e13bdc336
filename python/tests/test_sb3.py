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
