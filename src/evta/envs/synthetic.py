"""A biased random walk with absorbing ends, whose success probability is known in closed form.

The walker starts at ``start`` on ``0 … size``; each step it moves right with probability
``q(a) = clip(bias + action_gain·a, 0, 1)`` and left otherwise. Reaching ``size`` is success, reaching
0 or running out of ``max_steps`` is failure. Under a fixed action the success probability from
position ``x`` after ``t`` steps is a small dynamic program, :func:`success_probability`, which is the
answer a reward learner trained on rollouts of that policy must recover.

Observations are ``{"state": [x / size, t / max_steps]}`` (float32), so the process is Markov in one
frame and any window length sees enough.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np

from evta.data.episode import Episode
from evta.data.schema import Feature, ObservationSchema

TASK = "walk to the right end"


@functools.lru_cache(maxsize=32)
def _probability_table(size: int, max_steps: int, q: float) -> np.ndarray:
    """``P[t, x]``: probability of reaching ``size`` before 0 within the remaining ``max_steps - t`` steps."""
    table = np.zeros((max_steps + 1, size + 1))
    table[:, size] = 1.0
    for t in range(max_steps - 1, -1, -1):
        inner = q * table[t + 1, 2:] + (1 - q) * table[t + 1, :-2]
        table[t, 1:size] = inner
    return table


def success_probability(position: np.ndarray, step: np.ndarray, size: int = 10, max_steps: int = 40,
                        bias: float = 0.5) -> np.ndarray:
    """The true ``P(success | x, t)`` under action 0."""
    table = _probability_table(size, max_steps, float(bias))
    return table[np.asarray(step), np.asarray(position)]


class RandomWalkEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, size: int = 10, start: int = 5, max_steps: int = 40, bias: float = 0.5,
                 action_gain: float = 0.25, task: str = TASK):
        self.size, self.start, self.max_steps = size, start, max_steps
        self.bias, self.action_gain, self.task = bias, action_gain, task
        self.observation_space = gym.spaces.Dict(
            {"state": gym.spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)})
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.position, self.steps = start, 0

    def _obs(self) -> dict[str, np.ndarray]:
        return {"state": np.array([self.position / self.size, self.steps / self.max_steps], dtype=np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.position, self.steps = self.start, 0
        return self._obs(), {"success": False, "position": self.position, "step": 0}

    def step(self, action):
        a = float(np.asarray(action).reshape(-1)[0]) if action is not None else 0.0
        q = float(np.clip(self.bias + self.action_gain * a, 0.0, 1.0))
        self.position += 1 if self.np_random.random() < q else -1
        self.steps += 1
        success = self.position >= self.size
        failed = self.position <= 0
        terminated = success or failed
        truncated = not terminated and self.steps >= self.max_steps
        info = {"success": bool(success), "position": self.position, "step": self.steps}
        return self._obs(), float(success), terminated, truncated, info


def rollout(env: RandomWalkEnv, seed: int, policy=None) -> tuple[Episode, np.ndarray]:
    """One episode under ``policy(obs) -> action`` (default: action 0) and the true p at every frame."""
    obs, info = env.reset(seed=seed)
    states, positions, steps, actions = [obs["state"]], [info["position"]], [0], []
    done, success = False, False
    while not done:
        action = np.zeros(1, np.float32) if policy is None else np.asarray(policy(obs), np.float32).reshape(1)
        obs, _, terminated, truncated, info = env.step(action)
        states.append(obs["state"])
        positions.append(info["position"])
        steps.append(info["step"])
        actions.append(action)
        success = info["success"]
        done = terminated or truncated
    truth = success_probability(np.array(positions), np.array(steps), env.size, env.max_steps, env.bias)
    state = np.stack(states).astype(np.float32)
    ep = Episode(task=env.task, observations={"state": state}, success=success,
                 schema=ObservationSchema({"state": Feature.vector(state.shape[1])}),
                 actions=np.stack(actions).astype(np.float32),
                 meta={"source": "synthetic", "policy": "zero" if policy is None else "custom", "seed": seed,
                       "layout": int(env.start)})
    return ep, truth


def make_dataset(n: int, seed: int = 0, **env_kwargs) -> tuple[list[Episode], list[np.ndarray]]:
    """``n`` rollouts under action 0 and their true success probabilities."""
    env = RandomWalkEnv(**env_kwargs)
    pairs = [rollout(env, seed * 1_000_003 + i) for i in range(n)]
    return [p[0] for p in pairs], [p[1] for p in pairs]
