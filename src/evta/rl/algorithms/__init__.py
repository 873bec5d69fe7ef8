"""Policy optimisers behind one interface (:class:`Algorithm`), registered by name.

    from evta.rl.algorithms import get_algorithm, Budget
    algorithm = get_algorithm("ppo").with_options(seed=0, gamma=1.0)
    result = algorithm.train(start_policy, reward_spec, make_env, Budget(episodes=256))

A new algorithm is one file (a config dataclass and an :class:`Algorithm` subclass) and one line below.
"""

from evta.rl.algorithms.base import (
    ALGORITHMS,
    Algorithm,
    Budget,
    Callbacks,
    Marks,
    Result,
    add_algorithm_arguments,
    algorithm_from_args,
    changed_options,
    get_algorithm,
    names,
    option_classes,
    register,
)
from evta.rl.algorithms.grpo import GRPO
from evta.rl.algorithms.iql import IQL
from evta.rl.algorithms.ppo import PPO

register(PPO)
register(GRPO)
register(IQL)

__all__ = ["ALGORITHMS", "Algorithm", "Budget", "Callbacks", "Marks", "Result", "add_algorithm_arguments",
           "algorithm_from_args", "changed_options", "get_algorithm", "names", "option_classes",
           "register"]
