"""IQL behind the one interface: offline, from relabelled episodes (:mod:`evta.rl.iql`). Given no data,
it collects ``budget.episodes`` stochastic rollouts of the start policy and relabels them with the reward
once; its budget is ``budget.updates`` gradient updates."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from evta.rl.algorithms.base import Algorithm, Budget, Callbacks, EnvFactory, Result
from evta.rl.iql import IQLConfig

DATA_SEED = 2_000_000
"""Seeds of the collected rollouts: ``DATA_SEED + seed·100000 + i`` (apart from evaluation and GRPO seeds)."""


class IQL(Algorithm):
    name = "iql"
    config_cls = IQLConfig
    online = False
    lr_field = "actor_lr"
    progress_key = "iql_steps"

    def describe(self) -> str:
        return f"IQL (β {self.config.beta})"

    def collect(self, start: Any, reward: Any, make_env: EnvFactory, episodes: int) -> tuple[Any, float]:
        """Transitions of ``episodes`` rollouts of ``start``, relabelled with ``reward``, and their success rate."""
        import torch

        from evta.rl.grpo import sample_episode
        from evta.rl.iql import episodes_to_transitions

        generator = torch.Generator().manual_seed(self.config.seed)
        first = DATA_SEED + self.config.seed * 100_000
        env = make_env()
        try:
            rollouts = [sample_episode(env, start, first + i, generator)[0] for i in range(episodes)]
        finally:
            env.close()
        data = episodes_to_transitions(rollouts, [reward.episode(ep) for ep in rollouts])
        return data, float(np.mean([ep.success for ep in rollouts]))

    def train(self, start: Any, reward: Any, make_env: EnvFactory, budget: Budget,
              callbacks: Callbacks | None = None, data: Any = None) -> Result:
        from evta.rl import iql

        callbacks = callbacks or Callbacks()
        record: dict[str, Any] = {}
        if data is None:
            data, record["data_success"] = self.collect(start, reward, make_env, budget.episodes)
        cfg = dataclasses.replace(self.config, steps=budget.updates)
        policy, history, _ = iql.train_iql(data, start, cfg, callback_steps=callbacks.marks,
                                           callback=callbacks.on_mark)
        record.update(transitions=len(data), updates=cfg.steps, beta=cfg.beta)
        return Result(policy, history, record, episodes_used=budget.episodes, config=cfg)
