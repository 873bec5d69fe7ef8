"""PPO behind the one interface: stable-baselines3 from the BC weights (:mod:`evta.rl.ppo`). The reward
enters through each env (:meth:`evta.rl.reward.RewardSpec.wrap`)."""

from __future__ import annotations

from typing import Any

from evta.rl.algorithms.base import Algorithm, Budget, Callbacks, EnvFactory, Result
from evta.rl.ppo import PPOConfig


class PPO(Algorithm):
    name = "ppo"
    config_cls = PPOConfig
    exact_marks = False  # the actor copied out for on_mark draws from torch's global generator

    def describe(self) -> str:
        return f"PPO (γ {self.config.gamma}, λ {self.config.gae_lambda})"

    def train(self, start: Any, reward: Any, make_env: EnvFactory, budget: Budget,
              callbacks: Callbacks | None = None, data: Any = None) -> Result:
        import dataclasses

        from evta.rl.ppo import train_ppo
        from evta.rl.wrapper import StateObservation

        callbacks = callbacks or Callbacks()
        cfg = dataclasses.replace(self.config, episodes=budget.episodes)
        env_fns = [lambda: StateObservation(reward.wrap(make_env())) for _ in range(cfg.n_envs)]
        policy, record = train_ppo(env_fns, start, cfg, marks=callbacks.marks, on_mark=callbacks.on_mark)
        return Result(policy, [], {k: v for k, v in record.items() if k != "train_outcomes"},
                      episodes_used=record["episodes"], config=cfg)
