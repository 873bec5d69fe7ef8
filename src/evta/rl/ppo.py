"""Online PPO with stable-baselines3, continuing from the BC weights.

The learned reward enters through an env wrapper (:mod:`evta.rl.wrapper` or
:class:`evta.rl.baseline_rewards.BaselineRewardWrapper`), never inside the algorithm. The SB3
``MlpPolicy`` is built with the BC policy's layout (:func:`evta.rl.policies.sb3_policy_kwargs`) and
its actor overwritten with the BC weights (:func:`evta.rl.policies.to_sb3`), so before any update it
acts exactly as the BC policy; the critic starts fresh. Training stops after a budget of interaction
*episodes* (not steps), the unit every cell of the comparison shares.

Three things keep the estimator from favouring one reward's units over another's:

* **The critic cannot starve the actor.** SB3 steps actor and critic with one Adam and clips their
  joint gradient norm; a fresh critic facing returns of ≈ −40 (``p̂ − 1`` at γ 0.99) then owns the
  clipped norm and the actor's share falls to Adam's ε. Here ``policy.optimizer`` is an
  :class:`ActorCriticOptimizer`: one Adam per part, each with its own step size and gradient-norm clip.
* **Rewards on a common scale.** SB3's ``VecNormalize(norm_obs=False, norm_reward=True)`` divides each
  reward by the running std of the discounted return (no mean is subtracted: signs survive), so sparse
  [0, 1], RECAP [−1, 0] and ``p̂ − 1`` reach the critic and GAE in the same range, and multiplying a
  reward by a constant leaves the update unchanged.
* **Time-limit failures are terminal, for every reward.** SB3 bootstraps a truncated episode with
  ``γ·V(s_T)``; a fresh critic says ≈ 0 there, which for a non-positive reward is the value of success
  (RECAP's failure penalty hides that, ``p̂ − 1`` has none). :class:`TimeLimitAsTerminal` reports the cap
  as a termination, so every reward's return is the episode's return over the cap (what GRPO ranks and
  what RECAP's penalty assumes); ``bootstrap_time_limit=True`` restores SB3's bootstrap for every reward.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from evta.config import opt
from evta.rl.policies import GaussianPolicy, PolicyConfig, from_sb3, sb3_policy_kwargs, to_sb3

CRITIC_PREFIXES = ("mlp_extractor.value_net.", "value_net.")  # SB3 ActorCriticPolicy's critic


@dataclasses.dataclass
class PPOConfig:
    """Fields with help text are options of ``evta rl`` and the table (``--ppo-<field>``); the others are
    set by the runner."""

    episodes: int = 256
    """Interaction episodes in total (the budget)."""
    n_envs: int = opt(4, "PPO parallel envs")
    n_steps: int = opt(256, "PPO steps per env per rollout")
    batch_size: int = opt(256, "PPO minibatch size")
    n_epochs: int = opt(5, "PPO passes over each rollout")
    lr: float = opt(3e-5, "PPO actor step size; small, as for GRPO: the BC policy explores with σ ≈ 0.1, so "
                          "ratios move fast")
    critic_lr: float = opt(3e-4, "PPO critic step size (SB3's default): it starts fresh and must catch up with "
                                 "the returns")
    target_kl: float | None = opt(0.02, "PPO per-epoch early stop on the approximate KL (SB3's target_kl)")
    gamma: float = opt(0.99, "PPO discount γ")
    gae_lambda: float = opt(0.95, "PPO GAE λ")
    clip_range: float = opt(0.2, "PPO policy-ratio clipping")
    ent_coef: float = opt(0.0, "PPO entropy bonus")
    max_grad_norm: float = opt(0.5, "PPO gradient-norm clip of the actor alone")
    critic_max_grad_norm: float = opt(0.5, "PPO gradient-norm clip of the critic alone")
    normalize_reward: bool = opt(True, "PPO divides rewards by the running std of the discounted return (SB3's "
                                       "VecNormalize)")
    bootstrap_time_limit: bool = opt(False, "PPO bootstraps a time-limit end with γ·V(s_T) (SB3's rule); off: "
                                            "the time limit is terminal for every reward")
    seed: int = 0
    device: str = opt("cpu", "PPO torch device")


class ActorCriticOptimizer:
    """SB3's ``policy.optimizer`` as two Adams: the actor's and the critic's, each with its own step size
    and its own gradient-norm clip (SB3's joint clip is switched off by ``max_grad_norm=inf``).

    ``param_groups`` are the actor's, so SB3's learning-rate schedule drives the actor's step size only.
    """

    def __init__(self, policy: Any, actor_lr: float, critic_lr: float, actor_max_grad_norm: float,
                 critic_max_grad_norm: float, eps: float = 1e-5):
        named = list(policy.named_parameters())
        self.critic_params = [p for n, p in named if n.startswith(CRITIC_PREFIXES)]
        self.actor_params = [p for n, p in named if not n.startswith(CRITIC_PREFIXES)]
        if not self.critic_params or not self.actor_params:
            raise ValueError("ActorCriticOptimizer: expected an SB3 ActorCriticPolicy with separate actor and "
                             f"critic parameters, got {[n for n, _ in named]}")
        self.actor = torch.optim.Adam(self.actor_params, lr=actor_lr, eps=eps)
        self.critic = torch.optim.Adam(self.critic_params, lr=critic_lr, eps=eps)
        self.actor_max_grad_norm, self.critic_max_grad_norm = actor_max_grad_norm, critic_max_grad_norm
        self.last_grad_norms = (0.0, 0.0)

    @property
    def param_groups(self) -> list[dict[str, Any]]:
        return self.actor.param_groups

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.actor.zero_grad(set_to_none=set_to_none)
        self.critic.zero_grad(set_to_none=set_to_none)

    def step(self) -> None:
        actor_norm = torch.nn.utils.clip_grad_norm_(self.actor_params, self.actor_max_grad_norm)
        critic_norm = torch.nn.utils.clip_grad_norm_(self.critic_params, self.critic_max_grad_norm)
        self.last_grad_norms = (float(actor_norm), float(critic_norm))
        self.actor.step()
        self.critic.step()

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])


class TimeLimitAsTerminal(gym.Wrapper):
    """Report a time-limit truncation as a termination (``info["time_limit"] = True``), so SB3 does not
    bootstrap it: the cap is part of the task, and a failure at the cap is a failure."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if truncated and not terminated:
            info = {**info, "time_limit": True}
            terminated, truncated = True, False
        return obs, reward, terminated, truncated, info


def make_vec_env(env_fns: list[Callable[[], gym.Env]], cfg: PPOConfig) -> Any:
    """``DummyVecEnv(env_fns)`` with the config's time-limit rule and reward scaling."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    if not cfg.bootstrap_time_limit:
        env_fns = [lambda fn=fn: TimeLimitAsTerminal(fn()) for fn in env_fns]
    vec_env = DummyVecEnv(env_fns)
    vec_env.seed(cfg.seed)
    if cfg.normalize_reward:
        vec_env = VecNormalize(vec_env, norm_obs=False, norm_reward=True, gamma=cfg.gamma)
    return vec_env


def make_ppo(vec_env: Any, policy: GaussianPolicy, cfg: PPOConfig) -> Any:
    """An SB3 PPO whose actor is ``policy`` (weights copied exactly) and whose optimizer is an
    :class:`ActorCriticOptimizer`."""
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", vec_env, learning_rate=cfg.lr, n_steps=cfg.n_steps, batch_size=cfg.batch_size,
                n_epochs=cfg.n_epochs, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range,
                ent_coef=cfg.ent_coef, max_grad_norm=float("inf"), target_kl=cfg.target_kl,
                seed=cfg.seed, device=cfg.device,
                policy_kwargs=sb3_policy_kwargs(policy.config), verbose=0)
    to_sb3(policy, model.policy)
    model.policy.optimizer = ActorCriticOptimizer(model.policy, cfg.lr, cfg.critic_lr, cfg.max_grad_norm,
                                                  cfg.critic_max_grad_norm)
    return model


def _budget_callback(budget: int, policy_config: PolicyConfig, marks: Sequence[int],
                     on_mark: Callable[[int, GaussianPolicy], None] | None):
    from stable_baselines3.common.callbacks import BaseCallback

    from evta.rl.algorithms.base import Marks

    class EpisodeBudget(BaseCallback):
        """Stops PPO after ``budget`` finished episodes; records training outcomes; calls ``on_mark`` at marks."""

        def __init__(self):
            super().__init__()
            self.episodes, self.successes, self.marks = 0, [], Marks(marks, on_mark)

        def _on_step(self) -> bool:
            for done, info in zip(self.locals["dones"], self.locals["infos"]):
                if done:
                    self.episodes += 1
                    self.successes.append(bool(info.get("success", False)))
            if self.marks.reached(self.episodes):
                on_mark(min(self.episodes, budget), from_sb3(self.model.policy, policy_config))
            return self.episodes < budget

    return EpisodeBudget()


def train_ppo(env_fns: list[Callable[[], gym.Env]], policy: GaussianPolicy, cfg: PPOConfig,
              marks: Sequence[int] = (), on_mark: Callable[[int, GaussianPolicy], None] | None = None
              ) -> tuple[GaussianPolicy, dict[str, Any]]:
    """PPO for ``cfg.episodes`` episodes on :func:`make_vec_env` of ``env_fns`` (each env already
    reward-wrapped, observations the policy's state Box). Returns the fine-tuned actor and the record.

    ``on_mark(episodes, actor)`` runs once the finished episodes first reach each of ``marks``."""
    vec_env = make_vec_env(env_fns, cfg)
    model = make_ppo(vec_env, policy, cfg)
    callback = _budget_callback(cfg.episodes, policy.config, marks, on_mark)
    model.learn(total_timesteps=10**9, callback=callback)
    vec_env.close()
    actor = from_sb3(model.policy, policy.config)
    return actor, {"episodes": callback.episodes, "train_success": float(np.mean(callback.successes or [np.nan])),
                   "train_outcomes": callback.successes, "timesteps": int(model.num_timesteps)}
