"""A toy policy optimiser, the whole of it in one file: what adding an algorithm takes (its test registers it
with one line, ``register(Toy)``).

It rolls the start policy out for the budget, scores every episode with the reward, and returns the start
policy with ``shift`` added to its action mean. Its history holds each episode's return, so a test can check
that the reward reached it."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from evta.config import opt
from evta.rl.algorithms import Algorithm, Budget, Callbacks, Marks, Result


@dataclasses.dataclass
class ToyConfig:
    shift: float = opt(0.1, "toy: added to the policy's action mean")
    seed: int = 0


class Toy(Algorithm):
    name = "toy"
    config_cls = ToyConfig

    def train(self, start: Any, reward: Any, make_env: Any, budget: Budget, callbacks: Callbacks | None = None,
              data: Any = None) -> Result:
        from evta.rl.grpo import sample_episode

        callbacks = callbacks or Callbacks()
        marks = Marks(callbacks.marks, callbacks.on_mark)
        policy = start.copy()
        with torch.no_grad():
            policy.action_net.bias.add_(self.config.shift)
        env, history = make_env(), []
        try:
            for i in range(budget.episodes):
                episode, _ = sample_episode(env, start, 7_000_000 + i, torch.Generator().manual_seed(i))
                history.append({"episode": i, "return": float(np.sum(reward.episode(episode))),
                                "success": bool(episode.success)})
                if marks.reached(i + 1):
                    marks.on_mark(i + 1, policy)
        finally:
            env.close()
        return Result(policy, history, {"returns": [row["return"] for row in history]}, budget.episodes)
