"""The online reward wrappers: online == offline, resets, autoreset modes, info, mixing."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

from evta.data.episode import Episode
from evta.models.base import SuccessModel
from evta.rl.reward import dense_reward, success_step_of
from evta.rl.wrapper import OnlineScorer, SuccessRewardVectorWrapper, SuccessRewardWrapper

synthetic = pytest.importorskip("evta.envs.synthetic")
reward_model = pytest.importorskip("evta.models.reward_model")


class OracleModel(SuccessModel):
    """A model that IS the random walk's closed-form success probability of the newest frame."""

    def __init__(self, size=10, max_steps=40, bias=0.5, window=5, stride=2):
        super().__init__()
        self.size, self.max_steps, self.bias = size, max_steps, bias
        self.window, self.stride = window, stride
        self._dummy = torch.nn.Parameter(torch.zeros(1))

    @property
    def observation_keys(self):
        return ["state"]

    def encode_frames(self, frames):
        return frames["state"].float()[:, None, :]  # [N, 1, 2]

    def score_features(self, tasks, features, mask):
        newest = features[:, -1, 0]  # the anchor is always the last, never-padded frame
        assert bool(mask[:, -1].all())
        x = np.rint(newest[:, 0].numpy() * self.size).astype(int)
        t = np.rint(newest[:, 1].numpy() * self.max_steps).astype(int)
        return torch.from_numpy(synthetic.success_probability(x, t, self.size, self.max_steps, self.bias)).float()

    def check_episode(self, episode):
        pass


def small_model(seed=0, window=5, stride=2):
    torch.manual_seed(seed)
    ep, _ = synthetic.rollout(synthetic.RandomWalkEnv(), seed=0)
    model = reward_model.RewardModel.for_episodes([ep], obs_set="privileged", window=window, stride=stride,
                                                  text_encoder="hash", d_model=32, n_layers=1, n_heads=2)
    model.fit_normalizer("state", np.array([0.5, 0.5]), np.array([0.2, 0.3]))
    return model.eval()


def online_episode(env, seed, policy=None):
    """Roll out the wrapped env, returning the stored episode and the rewards/p̂ the wrapper gave."""
    obs, info = env.reset(seed=seed)
    states, rewards, probs = [obs["state"]], [], [info["success_probability"]]
    done, success = False, False
    while not done:
        action = np.zeros(1, np.float32) if policy is None else policy(obs)
        obs, r, term, trunc, info = env.step(action)
        states.append(obs["state"])
        rewards.append(r)
        probs.append(info["success_probability"])
        success, done = info["success"], term or trunc
    ep = Episode(task=synthetic.TASK, observations={"state": np.stack(states)}, success=bool(success))
    return ep, np.array(rewards), np.array(probs)


def test_single_env_reward_is_known_probability_minus_one():
    env = SuccessRewardWrapper(synthetic.RandomWalkEnv(), OracleModel())
    seen_success = seen_failure = False
    for seed in range(12):
        ep, rewards, probs = online_episode(env, seed)
        _, truth = synthetic.rollout(synthetic.RandomWalkEnv(), seed=seed)  # same seed, same walk
        np.testing.assert_allclose(probs, truth, atol=1e-6)
        np.testing.assert_allclose(rewards, dense_reward(truth[1:], success_step_of(ep)), atol=1e-6)
        if ep.success:
            assert rewards[-1] == 0.0
            seen_success = True
        else:
            seen_failure = True
    assert seen_success and seen_failure


@pytest.mark.parametrize("window,stride", [(5, 2), (3, 1), (1, 3)])
def test_single_env_online_equals_offline_predict(window, stride):
    model = small_model(window=window, stride=stride)
    env = SuccessRewardWrapper(synthetic.RandomWalkEnv(), model)
    for seed in range(4):
        ep, rewards, probs = online_episode(env, seed)
        offline = model.predict(ep)
        assert offline.std() > 1e-4  # the check below would be vacuous on a constant model
        np.testing.assert_allclose(probs, offline, atol=1e-5)
        np.testing.assert_allclose(rewards, dense_reward(offline[1:], success_step_of(ep)), atol=1e-5)


def test_env_reward_mixing():
    model = OracleModel()
    env = SuccessRewardWrapper(synthetic.RandomWalkEnv(), model, reward_weight=0.5, env_reward_weight=2.0)
    for seed in range(10):
        _, rewards, _ = online_episode(env, seed)
        plain = SuccessRewardWrapper(synthetic.RandomWalkEnv(), model)
        ep, base, _ = online_episode(plain, seed)
        env_r = np.zeros(len(base))
        env_r[-1] = float(ep.success)  # the walk pays 1.0 at success
        np.testing.assert_allclose(rewards, 0.5 * base + 2.0 * env_r, atol=1e-6)


def vector_rollout(mode, model, num_envs=3, steps=160):
    """Step a vector env with autoreset; cut the stream into per-env episodes as the mode defines them."""
    vec = gym.vector.SyncVectorEnv([lambda: synthetic.RandomWalkEnv() for _ in range(num_envs)],
                                   autoreset_mode=mode)
    env = SuccessRewardVectorWrapper(vec, model)
    obs, info = env.reset(seed=list(range(100, 100 + num_envs)))
    assert info["success_probability"].shape == (num_envs,)
    current = [{"states": [obs["state"][i]], "rewards": [], "probs": [info["success_probability"][i]]}
               for i in range(num_envs)]
    finished, autoreset_rewards = [], []
    pending = np.zeros(num_envs, bool)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (num_envs, 1)).astype(np.float32)
        obs, reward, term, trunc, info = env.step(actions)
        p = info["success_probability"]
        for i in range(num_envs):
            if mode == AutoresetMode.NEXT_STEP and pending[i]:
                autoreset_rewards.append(reward[i])
                current[i] = {"states": [obs["state"][i]], "rewards": [], "probs": [p[i]]}
                continue
            done = term[i] or trunc[i]
            state = info["final_obs"][i]["state"] if (mode == AutoresetMode.SAME_STEP and done) else obs["state"][i]
            cur = current[i]
            cur["states"].append(state)
            cur["rewards"].append(reward[i])
            cur["probs"].append(p[i])
            if done:
                success = bool(info["final_info"]["success"][i]) if mode == AutoresetMode.SAME_STEP \
                    else bool(info["success"][i])
                finished.append((cur, success))
                if mode == AutoresetMode.SAME_STEP:
                    current[i] = {"states": [obs["state"][i]], "rewards": [],
                                  "probs": [info["reset_success_probability"][i]]}
        pending = np.asarray(term) | np.asarray(trunc)
    return finished, autoreset_rewards


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_autoreset_online_equals_offline(mode):
    model = small_model(seed=1)
    finished, autoreset_rewards = vector_rollout(mode, model)
    assert len(finished) >= 6
    assert {s for _, s in finished} == {True, False}
    if mode == AutoresetMode.NEXT_STEP:
        assert autoreset_rewards and all(r == 0.0 for r in autoreset_rewards)
    for cur, success in finished:
        ep = Episode(task=synthetic.TASK, observations={"state": np.stack(cur["states"])}, success=success)
        offline = model.predict(ep)
        np.testing.assert_allclose(cur["probs"], offline, atol=1e-5)
        np.testing.assert_allclose(cur["rewards"], dense_reward(offline[1:], success_step_of(ep)), atol=1e-5)


def test_vector_oracle_reward_and_disabled_mode():
    vec = gym.vector.SyncVectorEnv([lambda: synthetic.RandomWalkEnv() for _ in range(2)],
                                   autoreset_mode=AutoresetMode.DISABLED)
    env = SuccessRewardVectorWrapper(vec, OracleModel(), autoreset_mode="Disabled")
    obs, info = env.reset(seed=[1, 2])
    np.testing.assert_allclose(info["success_probability"], synthetic.success_probability(np.array([5, 5]),
                                                                                      np.array([0, 0])))
    episodes_done = 0
    for _ in range(120):
        obs, reward, term, trunc, info = env.step(np.zeros((2, 1), np.float32))
        for i in range(2):
            x, t = info["position"][i], info["step"][i]
            truth = synthetic.success_probability(np.array([x]), np.array([t]))[0]
            assert info["success_probability"][i] == pytest.approx(truth, abs=1e-6)
            expected = 0.0 if info["success"][i] else truth - 1.0
            assert reward[i] == pytest.approx(expected, abs=1e-6)
        done = term | trunc
        if done.any():
            episodes_done += int(done.sum())
            obs, info = env.reset(options={"reset_mask": done})
            assert np.all(np.asarray(info["success_probability"])[done] ==
                          pytest.approx(synthetic.success_probability(np.array([5]), np.array([0]))[0]))
    assert episodes_done >= 3


def test_vector_env_requires_explicit_mode_and_keys():
    vec = gym.vector.SyncVectorEnv([lambda: synthetic.RandomWalkEnv()], autoreset_mode=AutoresetMode.NEXT_STEP)
    with pytest.raises(ValueError, match="autoreset mode"):
        SuccessRewardVectorWrapper(vec, OracleModel(), autoreset_mode=AutoresetMode.SAME_STEP)
    scorer = OnlineScorer(OracleModel(), 1, "t")
    with pytest.raises(ValueError, match="'state'"):
        scorer.observe({"corner": np.zeros((1, 4, 4, 3), np.uint8)}, [True])
    with pytest.raises(RuntimeError, match="before their first reset"):
        scorer.observe({"state": np.zeros((1, 2), np.float32)}, [False])
