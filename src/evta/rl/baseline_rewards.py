"""Reference rewards compared with eVTA under the same budget: sparse binary and RECAP-style.

Both are functions of an episode's length and outcome only (no model), offline per episode and online
per step (:class:`BaselineRewardWrapper`), so the table's cells differ only in the reward.

* ``sparse``: 1 at the first-success step, 0 everywhere else (the binary reward the paper beats).
* ``recap`` (the handcrafted reward of π0.6*/RECAP): −1 per step, 0 at the success step, and a large
  negative ``failure_penalty`` (default: ``max_steps``) added at the last step of a failure; every reward
  is divided by ``max_steps + failure_penalty`` so that each episode's return lies in [−1, 0]
  (returns normalised, as RECAP normalises values to (−1, 0)).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from evta.rl.reward import BASELINE_KINDS as BASELINE_REWARDS


def sparse_reward(num_steps: int, success_step: int | None) -> np.ndarray:
    """``[T]`` rewards: 1.0 at ``success_step``, 0 elsewhere (nothing after success)."""
    r = np.zeros(num_steps, np.float32)
    if success_step is not None:
        r[success_step] = 1.0
    return r


def recap_normaliser(max_steps: int, failure_penalty: float | None = None) -> float:
    return float(max_steps) + float(max_steps if failure_penalty is None else failure_penalty)


def recap_reward(num_steps: int, success_step: int | None, max_steps: int,
                 failure_penalty: float | None = None) -> np.ndarray:
    """``[T]`` RECAP-style rewards, normalised so that returns lie in [−1, 0].

    A failure that ends before ``max_steps`` (the env terminated it) also gets the penalty at its last step.
    """
    penalty = float(max_steps if failure_penalty is None else failure_penalty)
    r = -np.ones(num_steps, np.float64)
    if success_step is not None:
        r[success_step] = 0.0
        r[success_step + 1:] = 0.0
    elif num_steps:
        r[-1] -= penalty
    return (r / recap_normaliser(max_steps, penalty)).astype(np.float32)


def baseline_reward(kind: str, num_steps: int, success_step: int | None, max_steps: int) -> np.ndarray:
    if kind == "sparse":
        return sparse_reward(num_steps, success_step)
    if kind == "recap":
        return recap_reward(num_steps, success_step, max_steps)
    raise ValueError(f"unknown baseline reward {kind!r}; choose from {BASELINE_REWARDS}")


class BaselineRewardWrapper(gym.Wrapper):
    """The same rewards online, per step, for one env (episode length capped at ``max_steps``)."""

    def __init__(self, env: gym.Env, kind: str, max_steps: int, failure_penalty: float | None = None,
                 success_key: str = "success"):
        super().__init__(env)
        if kind not in BASELINE_REWARDS:
            raise ValueError(f"unknown baseline reward {kind!r}; choose from {BASELINE_REWARDS}")
        self.kind, self.max_steps, self.success_key = kind, int(max_steps), success_key
        self.failure_penalty = float(max_steps if failure_penalty is None else failure_penalty)
        self._succeeded = False

    def reset(self, **kwargs: Any):
        self._succeeded = False
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        success = bool(info.get(self.success_key, False))
        first = success and not self._succeeded
        if self._succeeded:
            reward = 0.0
        elif self.kind == "sparse":
            reward = 1.0 if first else 0.0
        else:
            reward = 0.0 if first else -1.0
            if not first and (terminated or truncated):
                reward -= self.failure_penalty
            reward /= recap_normaliser(self.max_steps, self.failure_penalty)
        self._succeeded = self._succeeded or success
        info = dict(info)
        info["env_reward"] = float(env_reward)
        return obs, float(reward), terminated, truncated, info
