"""Online PPO with stable-baselines3, continuing from the BC weights.

The learned reward enters through an env wrapper (:mod:`evta.rl.wrapper` or
:class:`evta.rl.baseline_rewards.BaselineRewardWrapper`), never inside the algorithm. The SB3
``MlpPolicy`` is built with the BC policy's layout (:func:`evta.rl.policies.sb3_policy_kwargs`) and
its actor overwritten with the BC weights (:func:`evta.rl.policies.to_sb3`), so before any update it
acts exactly as the BC policy; the critic starts fresh. Training stops after a budget of interaction
*episodes* (not steps), the unit every cell of the comparison shares.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from .policies import GaussianPolicy, PolicyConfig, from_sb3, sb3_policy_kwargs, to_sb3


@dataclasses.dataclass
class PPOConfig:
    episodes: int = 256
    """Interaction episodes in total (the budget)."""
    n_envs: int = 4
    n_steps: int = 256
    """Steps per env per rollout."""
    batch_size: int = 256
    n_epochs: int = 5
    lr: float = 3e-5
    """Small, as for GRPO: the BC policy explores with σ ≈ 0.1, so ratios move fast."""
    target_kl: float | None = 0.02
    """SB3's per-epoch early stop on the approximate KL."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    seed: int = 0
    device: str = "cpu"


def make_ppo(vec_env: Any, policy: GaussianPolicy, cfg: PPOConfig) -> Any:
    """An SB3 PPO whose actor is ``policy`` (weights copied exactly)."""
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", vec_env, learning_rate=cfg.lr, n_steps=cfg.n_steps, batch_size=cfg.batch_size,
                n_epochs=cfg.n_epochs, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range,
                ent_coef=cfg.ent_coef, max_grad_norm=cfg.max_grad_norm, target_kl=cfg.target_kl,
                seed=cfg.seed, device=cfg.device,
                policy_kwargs=sb3_policy_kwargs(policy.config), verbose=0)
    to_sb3(policy, model.policy)
    return model


def _budget_callback(budget: int, policy_config: PolicyConfig, eval_every: int,
                     on_eval: Callable[[int, GaussianPolicy], None] | None):
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeBudget(BaseCallback):
        """Stops PPO after ``budget`` finished episodes; records training outcomes; evaluates periodically."""

        def __init__(self):
            super().__init__()
            self.episodes, self.successes, self.next_eval = 0, [], eval_every

        def _on_step(self) -> bool:
            for done, info in zip(self.locals["dones"], self.locals["infos"]):
                if done:
                    self.episodes += 1
                    self.successes.append(bool(info.get("success", False)))
            if on_eval is not None and eval_every > 0 and self.episodes >= self.next_eval:
                self.next_eval += eval_every
                on_eval(min(self.episodes, budget), from_sb3(self.model.policy, policy_config))
            return self.episodes < budget

    return EpisodeBudget()


def train_ppo(env_fns: list[Callable[[], gym.Env]], policy: GaussianPolicy, cfg: PPOConfig, eval_every: int = 0,
              on_eval: Callable[[int, GaussianPolicy], None] | None = None
              ) -> tuple[GaussianPolicy, dict[str, Any]]:
    """PPO for ``cfg.episodes`` episodes on ``DummyVecEnv(env_fns)`` (each env already reward-wrapped,
    observations the policy's state Box). Returns the fine-tuned actor and the training record."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec_env = DummyVecEnv(env_fns)
    vec_env.seed(cfg.seed)
    model = make_ppo(vec_env, policy, cfg)
    callback = _budget_callback(cfg.episodes, policy.config, eval_every, on_eval)
    model.learn(total_timesteps=10**9, callback=callback)
    vec_env.close()
    actor = from_sb3(model.policy, policy.config)
    return actor, {"episodes": callback.episodes, "train_success": float(np.mean(callback.successes or [np.nan])),
                   "train_outcomes": callback.successes, "timesteps": int(model.num_timesteps)}
