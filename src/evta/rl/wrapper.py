"""Online rewards: gymnasium wrappers that score the success-probability model as the env runs.

Each environment keeps the encoded features of its current episode's recent frames (never raw frames):
per step only the newest observation of every environment is encoded (one ``encode_frames`` batch)
and all windows are scored in one ``score_features`` batch. Windows follow the protocol
(:func:`evta.data.windows.window_indices` with the model's window and stride, in environment steps), so the
reward of a rollout equals ``model.predict(episode) − 1`` on the same rollout stored offline; the first
step of an episode sees only the reset observation, left-padded.

The reward of step ``t`` is scored on the window ending at ``o_{t+1}`` and anchored by
:func:`evta.rl.reward.step_reward` (``p̂ − 1``; 0 at the first success; 0 after it). The raw ``p̂`` is
in ``info["success_probability"]``. ``reward = reward_weight · r_model + env_reward_weight · r_env``.

Vector environments must say how they autoreset (gymnasium 1.x ``metadata["autoreset_mode"]``):
``NEXT_STEP`` (the default): the step after a done returns the reset observation with reward 0 and
ignores the action, so that step starts a new window and gets reward 0 here too; ``SAME_STEP``: the
done step's reward is scored on ``info["final_obs"]`` and the returned reset observation starts a new
window; ``DISABLED``: ``reset(options={"reset_mask": m})`` restarts the windows of the masked envs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from evta.data.windows import PAD, window_indices
from evta.models import scoring
from evta.models.base import SuccessModel
from evta.rl.reward import step_reward


def task_of(env: gym.Env) -> str:
    """The instruction a model is conditioned on: ``env.instruction`` (MetaWorld) or ``env.task``."""
    base = env.unwrapped
    for attr in ("instruction", "task"):
        value = getattr(base, attr, None)
        if isinstance(value, str) and value:
            return value
    raise ValueError(f"{type(base).__name__}: cannot tell the task string; pass task=... to the wrapper")


class OnlineScorer:
    """Per-environment windows of encoded frames, scored in one batch. Usable without any gym wrapper.

    ``observe(frames, new_episode, env_ids)``: ``frames`` holds the newest observation of each listed
    env (``{key: array[n, ...]}``); envs flagged ``new_episode`` start a window at that frame (frame 0),
    the others append it. Returns ``p̂`` of each listed env's window ending at that frame.
    """

    def __init__(self, model: SuccessModel, num_envs: int, tasks: str | Sequence[str]):
        self.model = model
        self.num_envs = int(num_envs)
        self.tasks = [tasks] * self.num_envs if isinstance(tasks, str) else list(tasks)
        if len(self.tasks) != self.num_envs:
            raise ValueError(f"OnlineScorer: {len(self.tasks)} tasks for {self.num_envs} envs")
        self.window, self.stride = int(model.window), int(model.stride)
        self.span = (self.window - 1) * self.stride + 1  # frames a window can reach back
        self.keys = list(model.observation_keys)
        self.frame_index = np.full(self.num_envs, -1, dtype=np.int64)  # newest frame of the episode
        self._features: torch.Tensor | None = None  # [num_envs, span, F, d], slot = frame % span

    def _tensors(self, frames: dict[str, np.ndarray], n: int) -> dict[str, torch.Tensor]:
        for key in self.keys:
            if key in frames and np.shape(frames[key])[0] != n:
                raise ValueError(f"observation[{key!r}]: expected {n} frames, got shape {np.shape(frames[key])}")
        return scoring.as_tensors(self.model, frames)

    @torch.no_grad()
    def observe(self, frames: dict[str, np.ndarray], new_episode: np.ndarray | Sequence[bool],
                env_ids: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        ids = np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64)
        if ids.size == 0:
            return np.zeros(0, np.float32)
        new_episode = np.broadcast_to(np.asarray(new_episode, dtype=bool), ids.shape)
        started = self.frame_index[ids] >= 0
        if not np.all(new_episode | started):
            bad = ids[~(new_episode | started)].tolist()
            raise RuntimeError(f"OnlineScorer: envs {bad} stepped before their first reset")
        was_training = self.model.training
        self.model.eval()
        try:
            feats = self.model.encode_frames(self._tensors(frames, len(ids)))  # [n, F, d]
            if self._features is None:
                self._features = feats.new_zeros((self.num_envs, self.span, *feats.shape[1:]))
            self.frame_index[ids] = np.where(new_episode, 0, self.frame_index[ids] + 1)
            slots = torch.from_numpy(self.frame_index[ids] % self.span).to(feats.device)
            self._features[torch.from_numpy(ids).to(feats.device), slots] = feats
            return self.score(ids)
        finally:
            self.model.train(was_training)

    def score(self, ids: np.ndarray) -> np.ndarray:
        """``p̂`` of the current window of each env in ``ids`` (one ``score_features`` batch)."""
        idx = window_indices(self.frame_index[ids], self.window, self.stride)  # [n, w], PAD before frame 0
        mask = idx != PAD
        slots = np.where(mask, idx % self.span, 0)
        dev = self._features.device
        rows = torch.from_numpy(ids).to(dev)[:, None]
        windows = self._features[rows, torch.from_numpy(slots).to(dev)]
        mask_t = torch.from_numpy(mask).to(dev)
        p = self.model.score_features([self.tasks[i] for i in ids], scoring.masked(windows, mask_t), mask_t)
        return p.float().cpu().numpy()


def _mix(reward_weight: float, model_reward: np.ndarray | float, env_weight: float,
         env_reward: np.ndarray | float) -> Any:
    if env_weight == 0.0:
        return reward_weight * np.asarray(model_reward, dtype=np.float64)
    return reward_weight * np.asarray(model_reward, np.float64) + env_weight * np.asarray(env_reward, np.float64)


class SuccessRewardWrapper(gym.Wrapper):
    """Dense success-probability reward for one environment (see the module docstring)."""

    def __init__(self, env: gym.Env, model: SuccessModel, reward_weight: float = 1.0,
                 env_reward_weight: float = 0.0, task: str | None = None, success_key: str = "success"):
        super().__init__(env)
        self.reward_weight, self.env_reward_weight = float(reward_weight), float(env_reward_weight)
        self.success_key = success_key
        self.scorer = OnlineScorer(model, 1, task if task is not None else task_of(env))
        self._succeeded = False

    def _batch(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not isinstance(obs, dict):
            raise ValueError(f"SuccessRewardWrapper: observations must be dicts with keys "
                             f"{self.scorer.keys}, got {type(obs).__name__}")
        return {k: np.asarray(v)[None] for k, v in obs.items()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        p = self.scorer.observe(self._batch(obs), [True])
        self._succeeded = False
        info = dict(info)
        info["success_probability"] = float(p[0])
        return obs, info

    def step(self, action):
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        p = float(self.scorer.observe(self._batch(obs), [False])[0])
        success = bool(info.get(self.success_key, False))
        model_reward = step_reward(p, success and not self._succeeded, after_success=self._succeeded)
        self._succeeded = self._succeeded or success
        info = dict(info)
        info["success_probability"] = p
        info["model_reward"] = model_reward
        info["env_reward"] = float(env_reward)
        reward = float(_mix(self.reward_weight, model_reward, self.env_reward_weight, env_reward))
        return obs, reward, terminated, truncated, info


def _mode_of(vec_env: gym.vector.VectorEnv) -> AutoresetMode:
    mode = vec_env.metadata.get("autoreset_mode")
    if mode is None:
        raise ValueError(f"{type(vec_env).__name__}: metadata has no 'autoreset_mode'; create the vector env "
                         "with an explicit autoreset_mode (gymnasium>=1.1)")
    return AutoresetMode(mode) if not isinstance(mode, AutoresetMode) else mode


def _info_array(info: dict[str, Any], key: str, n: int, default: Any = False) -> np.ndarray:
    if key not in info:
        return np.full(n, default)
    values = np.asarray(info[key])
    present = np.asarray(info.get(f"_{key}", np.ones(n, bool)), bool)
    return np.where(present, values, default)


class SuccessRewardVectorWrapper(gym.vector.VectorWrapper):
    """Dense success-probability reward for a gymnasium vector env, all envs scored in one batch."""

    def __init__(self, env: gym.vector.VectorEnv, model: SuccessModel, reward_weight: float = 1.0,
                 env_reward_weight: float = 0.0, tasks: str | Sequence[str] | None = None,
                 success_key: str = "success", autoreset_mode: AutoresetMode | str | None = None):
        super().__init__(env)
        self.mode = _mode_of(env)
        if autoreset_mode is not None and AutoresetMode(autoreset_mode) != self.mode:
            raise ValueError(f"SuccessRewardVectorWrapper: expected autoreset mode {AutoresetMode(autoreset_mode)}, "
                             f"the vector env uses {self.mode}")
        if tasks is None:
            envs = getattr(env.unwrapped, "envs", None)
            if envs is None:
                raise ValueError("SuccessRewardVectorWrapper: cannot read the sub-envs' tasks; pass tasks=...")
            tasks = [task_of(e) for e in envs]
        self.reward_weight, self.env_reward_weight = float(reward_weight), float(env_reward_weight)
        self.success_key = success_key
        self.scorer = OnlineScorer(model, env.num_envs, tasks)
        self._needs_reset = np.zeros(env.num_envs, bool)  # NEXT_STEP: this step returns a reset obs
        self._succeeded = np.zeros(env.num_envs, bool)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        n = self.num_envs
        mask = np.ones(n, bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], bool)
        ids = np.flatnonzero(mask)
        p_all = np.full(n, np.nan, np.float32)
        p_all[ids] = self.scorer.observe({k: np.asarray(v)[ids] for k, v in obs.items()}, True, ids)
        keep = ~mask & (self.scorer.frame_index >= 0)  # envs not reset keep their window and score
        if keep.any():
            p_all[keep] = self.scorer.score(np.flatnonzero(keep))
        self._needs_reset[mask] = False
        self._succeeded[mask] = False
        info = dict(info)
        info["success_probability"], info["_success_probability"] = p_all, np.ones(n, bool)
        return obs, info

    def step(self, actions):
        obs, env_reward, terminated, truncated, info = self.env.step(actions)
        n = self.num_envs
        env_reward = np.asarray(env_reward, np.float64)
        done = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        success = _info_array(info, self.success_key, n, False).astype(bool)
        info = dict(info)

        frames = {k: np.asarray(v) for k, v in obs.items()}
        if self.mode == AutoresetMode.SAME_STEP and done.any():
            # info holds the reset's info for the done envs; their step's info is in final_info
            final_info = info.get("final_info", {})
            if isinstance(final_info, dict):
                final_success = _info_array(final_info, self.success_key, n, False).astype(bool)
            else:
                final_success = np.array([bool(fi.get(self.success_key, False)) if isinstance(fi, dict) else False
                                          for fi in final_info])
            success = np.where(done, final_success, success)
            # the done envs' returned obs are already the next episode's: score the final obs first
            final = info.get("final_obs")
            if final is None:
                raise RuntimeError("SAME_STEP autoreset without info['final_obs']")
            frames = {k: v.copy() for k, v in frames.items()}
            for i in np.flatnonzero(done):
                for k in frames:
                    frames[k][i] = final[k][i] if isinstance(final, dict) else final[i][k]
        starts = self._needs_reset.copy() if self.mode == AutoresetMode.NEXT_STEP else np.zeros(n, bool)
        p = self.scorer.observe(frames, starts)

        model_reward = np.zeros(n, np.float64)
        for i in range(n):
            if starts[i]:
                self._succeeded[i] = False
                continue  # the autoreset step: no transition happened, the env's reward is 0 as well
            model_reward[i] = step_reward(p[i], bool(success[i]) and not self._succeeded[i],
                                          after_success=bool(self._succeeded[i]))
            self._succeeded[i] = self._succeeded[i] or bool(success[i])

        if self.mode == AutoresetMode.SAME_STEP and done.any():
            ids = np.flatnonzero(done)
            reset_p = self.scorer.observe({k: np.asarray(v)[ids] for k, v in obs.items()}, True, ids)
            self._succeeded[ids] = False
            info["reset_success_probability"] = np.where(done, 0.0, np.nan)
            info["reset_success_probability"][ids] = reset_p
        if self.mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = done.copy()

        reward = _mix(self.reward_weight, model_reward, self.env_reward_weight, env_reward)
        info["success_probability"], info["_success_probability"] = p, np.ones(n, bool)
        info["model_reward"], info["_model_reward"] = model_reward, np.ones(n, bool)
        return obs, reward, terminated, truncated, info


class StateObservation(gym.ObservationWrapper):
    """Expose one vector of a dict observation (the policy's state) as a Box, after reward wrappers."""

    def __init__(self, env: gym.Env, key: str = "state"):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or key not in space.spaces:
            raise ValueError(f"StateObservation: the env's observations have no {key!r} entry ({space})")
        self.key = key
        self.observation_space = space.spaces[key]

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(observation[self.key], dtype=np.float32)
