"""GRPO behind the one interface: group-relative advantages (episode or step level), no critic
(:mod:`evta.rl.grpo`). The reward is applied to each finished episode."""

from __future__ import annotations

import dataclasses
from typing import Any

from evta.rl.algorithms.base import Algorithm, Budget, Callbacks, EnvFactory, Marks, Result
from evta.rl.grpo import GRPOConfig


class GRPO(Algorithm):
    name = "grpo"
    config_cls = GRPOConfig
    groups_rollouts = True

    def run_config(self, budget: Budget) -> GRPOConfig:
        """The config of one run: the budget, and where its groups start in the stream of layouts."""
        return dataclasses.replace(self.config, episodes=budget.episodes, layout_seed=budget.layout_seed,
                                   first_group=budget.first_episode // self.config.group_size)

    def episodes_used(self, budget: Budget) -> int:
        per_iteration = self.config.group_size * self.config.groups
        return max(1, budget.episodes // per_iteration) * per_iteration  # whole iterations, at least one

    def describe(self) -> str:
        return f"{self.config.advantage}-level GRPO (groups of {self.config.group_size})"

    def train(self, start: Any, reward: Any, make_env: EnvFactory, budget: Budget,
              callbacks: Callbacks | None = None, data: Any = None) -> Result:
        from evta.rl import grpo

        callbacks = callbacks or Callbacks()
        marks = Marks(callbacks.marks, callbacks.on_mark)

        def on_iteration(row: dict[str, Any], policy: Any) -> None:
            if marks.reached(row["episodes"]):
                marks.on_mark(row["episodes"], policy)

        cfg = self.run_config(budget)
        env = make_env()
        try:
            policy, history = grpo.train_grpo(env, start, reward.episode, cfg,
                                              on_iteration=on_iteration, on_group=callbacks.on_rollouts)
        finally:
            env.close()
        record = {"episodes": history[-1]["episodes"], "train_success": [row["train_success"] for row in history],
                  "group_tau_a": [row["group_tau_a"] for row in history]}
        return Result(policy, history, record, episodes_used=history[-1]["episodes"], config=cfg)
