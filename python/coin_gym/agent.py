"""`Agent`: a run folder of ``coin train`` acting from Python."""

from __future__ import annotations

import os

import numpy as np

from coin_gym import _core


class Agent:
    """A trained agent: the run's modules, played through the model code ``coin eval`` uses
    (greedy actions, on the CPU).

    ``act(observations, combination)`` takes the observation ``Dict`` of a
    :class:`~coin_gym.CoinVectorEnv` (a batch) or of a :class:`~coin_gym.CoinEnv` (one
    observation) of that combination, and returns the actions: an ``int64`` array, or an int.
    Images must be ``image_size`` pixels, the size the agent was trained on.
    """

    def __init__(self, run_dir: str | os.PathLike):
        self._agent = _core.Agent(os.fspath(run_dir))

    @property
    def image_size(self) -> int:
        return self._agent.image_size

    @property
    def trained_on(self) -> list[str]:
        """The combinations the agent was trained on (``obs:action:instruction``)."""
        return self._agent.trained_on

    def act(self, observations: dict, combination: str):
        single = _is_single(observations.get("instruction"))
        if single:
            observations = {k: _batch_of_one(v) for k, v in observations.items()}
        actions = self._agent.act(observations, combination)
        return int(actions[0]) if single else actions


def _is_single(instruction) -> bool:
    return isinstance(instruction, str) or (isinstance(instruction, np.ndarray) and instruction.ndim == 1)


def _batch_of_one(value):
    return (value,) if isinstance(value, str) else np.asarray(value)[None]
