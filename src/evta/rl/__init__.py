"""The reward in RL: the transform and the one reward specification (``reward``), online wrappers
(``wrapper``), offline relabelling (``relabel``), baseline rewards, and small policy-optimisation drivers
(BC, PPO, GRPO, IQL), which fine-tuning reaches through one interface and registry (``algorithms``).

Submodules import torch / stable-baselines3 only when used; import what you need, e.g.
``from evta.rl.reward import dense_reward`` or ``from evta.rl.wrapper import SuccessRewardWrapper``.
"""

from evta.rl.reward import dense_reward, episode_rewards, step_reward, success_step_of

__all__ = ["dense_reward", "episode_rewards", "step_reward", "success_step_of"]
