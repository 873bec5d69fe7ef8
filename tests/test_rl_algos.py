"""BC, GRPO, IQL, PPO-from-BC, and `evta rl` smoke runs, all with tiny budgets."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from evta.rl.bc import BCConfig, train_bc
from evta.rl.grpo import GRPOConfig, clipped_objective, group_advantages, step_group_advantages, train_grpo
from evta.rl.iql import IQL, IQLConfig, Transitions, _batch, expectile_loss, train_iql
from evta.rl.policies import GaussianPolicy, PolicyConfig, from_sb3

synthetic = pytest.importorskip("evta.envs.synthetic")


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny networks on a shared 2-core machine: one thread is several times faster than two."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_bc_learns_a_tiny_dataset():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(256, 3)).astype(np.float32) * [1.0, 5.0, 0.1] + [0.0, 3.0, -1.0]
    actions = np.tanh(states @ np.array([[0.5, -0.3], [0.1, 0.2], [2.0, 0.0]], np.float32)).astype(np.float32)
    policy, history = train_bc(states, actions, BCConfig(epochs=60, hidden=(32, 32), batch_size=64, lr=3e-3))
    assert history[-1] < 0.1 * history[0]
    pred = policy(torch.from_numpy(states)).detach().numpy()
    assert np.abs(pred - actions).mean() < 0.05


def test_policy_save_load_round_trip(tmp_path):
    policy = GaussianPolicy(PolicyConfig(obs_dim=3, act_dim=2, hidden=(8,)))
    policy.fit_normalizer(np.random.default_rng(1).normal(size=(20, 3)))
    policy.save_pretrained(tmp_path / "p")
    loaded = GaussianPolicy.from_pretrained(tmp_path / "p")
    x = torch.randn(5, 3)
    torch.testing.assert_close(loaded(x), policy(x))
    with pytest.raises(FileNotFoundError, match="no policy checkpoint"):
        GaussianPolicy.from_pretrained(tmp_path / "missing")


def test_group_advantages_hand_computed():
    returns = np.array([[1.0, 2.0, 3.0, 6.0], [5.0, 5.0, 5.0, 5.0]])
    # group 0: mean 3, population std sqrt((4 + 1 + 0 + 9) / 4) = sqrt(3.5)
    expected0 = np.array([-2.0, -1.0, 0.0, 3.0]) / np.sqrt(3.5)
    adv = group_advantages(returns)
    np.testing.assert_allclose(adv[0], expected0, atol=1e-6)
    np.testing.assert_array_equal(adv[1], 0.0)  # all-equal returns carry no signal


def test_step_group_advantages_hand_computed():
    # returns-to-go [2, 1], [0], [0, 1, 1]; padded with 0 after an episode ends:
    #   [[2, 1, 0], [0, 0, 0], [0, 1, 1]]; episode returns [2, 0, 0]: population std sqrt(8/9)
    # leave-one-out means per step: for 0 [0, .5, .5], for 1 [1, 1, .5], for 2 [1, .5, 0]
    step = step_group_advantages([np.array([1.0, 1.0]), np.array([0.0]), np.array([-1.0, 0.0, 1.0])])
    std = np.sqrt(8 / 9)
    np.testing.assert_allclose(step[0], np.array([2.0, 0.5]) / std, atol=1e-6)
    np.testing.assert_allclose(step[1], np.array([-1.0]) / std, atol=1e-6)
    np.testing.assert_allclose(step[2], np.array([-1.0, 0.5, 1.0]) / std, atol=1e-6)
    # equal episode returns: nothing to rank, even where the returns-to-go differ
    flat = step_group_advantages([np.array([1.0, 0.0]), np.array([0.0, 1.0])])
    assert all((a == 0).all() for a in flat)
    # invariant to the reward's scale
    rewards = [np.array([-0.5, -0.2]), np.array([-0.9, -0.9, -0.1]), np.array([0.0])]
    for a, b in zip(step_group_advantages(rewards), step_group_advantages([40 * r for r in rewards])):
        np.testing.assert_allclose(a, b, atol=1e-9)
    with pytest.raises(ValueError, match="at least 2"):
        step_group_advantages([np.array([1.0])])


def _pooled_step_advantages(rewards):
    """The former step mode: returns-to-go normalised by their statistics pooled over the group's steps."""
    from evta.rl.grpo import returns_to_go

    rtg = [returns_to_go(r) for r in rewards]
    pooled = np.concatenate(rtg)
    return [(x - pooled.mean()) / pooled.std() for x in rtg]


def _constant_in_time_batch(seed=0, groups=16, group_size=8, horizon=50, success_rate=0.0):
    """Groups of rollouts whose per-step reward is constant in time (``p − 1``, one p per rollout); a
    fraction succeed early (0 at the success step, as the dense transform anchors it)."""
    rng = np.random.default_rng(seed)
    batch = []
    for _ in range(groups):
        group = []
        for _ in range(group_size):
            p = rng.uniform(0.1, 0.4)
            if rng.uniform() < success_rate:
                r = np.full(int(rng.integers(10, horizon)), p - 1.0)
                r[-1] = 0.0
            else:
                r = np.full(horizon, p - 1.0)
            group.append(r)
        batch.append(group)
    return batch


def _corr_with_t(batch, estimator):
    t = np.concatenate([np.arange(len(r)) for group in batch for r in group])
    adv = np.concatenate([a for group in batch for a in estimator(group)])
    return float(np.corrcoef(adv, t)[0, 1])


def test_step_advantages_do_not_encode_the_time_step():
    """The goal: on a fixed batch, a reward constant in time gives step-level advantages uncorrelated with t
    (the pooled estimator they replace was a clock)."""
    batch = _constant_in_time_batch()
    assert _corr_with_t(batch, _pooled_step_advantages) > 0.9
    # every rollout the same length: exactly 0 (the leave-one-out deviations sum to 0 at every step)
    assert abs(_corr_with_t(batch, step_group_advantages)) < 1e-9
    # early successes (shorter episodes, 0 to go afterwards) still leave no clock
    mixed = _constant_in_time_batch(success_rate=0.25)
    assert abs(_corr_with_t(mixed, step_group_advantages)) < 0.1
    # what is left is the reward's own ranking: the best rollout of a group is ahead at every step, the
    # worst behind
    for group in batch:
        adv = step_group_advantages(group)
        per_step = [r[0] for r in group]
        assert (adv[int(np.argmax(per_step))] > 0).all() and (adv[int(np.argmin(per_step))] < 0).all()


def test_clipped_objective_hand_computed():
    logp_old = torch.zeros(3)
    logp_new = torch.log(torch.tensor([1.5, 0.5, 1.1]))
    adv = torch.tensor([1.0, -1.0, 2.0])
    loss, stats = clipped_objective(logp_new, logp_old, adv, clip=0.2)
    # min(1.5*1, 1.2*1) = 1.2; min(0.5*-1, 0.8*-1) = -0.8; min(1.1*2, 1.1*2) = 2.2
    assert float(loss) == pytest.approx(-(1.2 - 0.8 + 2.2) / 3, abs=1e-6)
    assert stats["clip_fraction"] == pytest.approx(2 / 3)


def test_grpo_improves_the_random_walk():
    """Positive actions push the walker right: GRPO on the sparse reward must raise the mean action."""
    from evta.rl.baseline_rewards import sparse_reward
    from evta.rl.reward import success_step_of

    env = synthetic.RandomWalkEnv(size=6, start=3, max_steps=20, bias=0.5, action_gain=0.4)
    policy = GaussianPolicy(PolicyConfig(obs_dim=2, act_dim=1, hidden=(16,), init_log_std=-0.5))
    with torch.no_grad():
        policy.action_net.bias.fill_(-0.3)
    before = float(policy(torch.tensor([[0.5, 0.0]])).detach())
    cfg = GRPOConfig(episodes=96, group_size=8, groups=2, lr=3e-2, update_epochs=2, seed=0)
    tuned, history = train_grpo(env, policy, lambda ep: sparse_reward(len(ep.actions), success_step_of(ep)), cfg)
    after = float(tuned(torch.tensor([[0.5, 0.0]])).detach())
    assert len(history) == 6 and history[-1]["episodes"] == 96
    assert after > before + 0.2
    assert float(policy(torch.tensor([[0.5, 0.0]])).detach()) == before  # the input policy is left untouched


def test_expectile_loss_hand_computed():
    diff = torch.tensor([1.0, -2.0])
    assert float(expectile_loss(diff, 0.7)) == pytest.approx((0.7 * 1.0 + 0.3 * 4.0) / 2)
    assert float(expectile_loss(diff, 0.5)) == pytest.approx((0.5 * 1.0 + 0.5 * 4.0) / 2)


def tiny_transitions(n=64, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, 3)).astype(np.float32)
    a = np.clip(rng.normal(size=(n, 2)), -1, 1).astype(np.float32)
    r = (-(a[:, 0] - 0.5) ** 2).astype(np.float32)  # a known best action
    return Transitions(s, a, r, rng.normal(size=(n, 3)).astype(np.float32), np.zeros(n, np.float32))


def test_iql_step_reduces_loss_and_caps_weights():
    data = tiny_transitions()
    actor = GaussianPolicy(PolicyConfig(obs_dim=3, act_dim=2, hidden=(16,)))
    # raw advantages of fresh critics are ≈ 0, so the weights hardly move in one step and the actor losses
    # before and after compare the same objective (standardised advantages reshuffle the weights)
    learner = IQL(actor, IQLConfig(hidden=(16,), critic_lr=1e-2, value_lr=1e-2, actor_lr=1e-2,
                                   advantage_scale="none"))
    batch = _batch(data, np.arange(len(data)))
    before = {k: float(v.detach()) for k, v in learner.losses(batch).items()}
    learner.update(batch)
    after = {k: float(v.detach()) for k, v in learner.losses(batch).items()}
    assert after["q"] < before["q"]
    assert after["value"] < before["value"]
    assert after["actor"] < before["actor"]
    # the advantage weight never exceeds max_weight
    capped = IQL(actor, IQLConfig(hidden=(16,), beta=1e6, max_weight=20.0))
    with torch.no_grad():
        capped.q1_target[-1].bias.fill_(100.0)
        capped.q2_target[-1].bias.fill_(100.0)
    assert float(capped.losses(batch)["weight_mean"]) == pytest.approx(20.0)


def test_iql_prefers_high_advantage_actions():
    data = tiny_transitions(n=512, seed=1)
    actor = GaussianPolicy(PolicyConfig(obs_dim=3, act_dim=2, hidden=(32,)))
    tuned, history, _ = train_iql(data, actor, IQLConfig(steps=200, hidden=(32,), beta=3.0, gamma=0.0,
                                                         actor_lr=3e-3, critic_lr=3e-3, value_lr=3e-3))
    first_dim = tuned(torch.from_numpy(data.states)).detach().numpy()[:, 0]
    assert abs(first_dim.mean() - 0.5) < abs(first_dim.mean() - data.actions[:, 0].mean())
    assert history[-1]["q"] < history[0]["q"]


def test_iql_weights_do_not_depend_on_the_reward_units():
    """AWR weights of advantages multiplied by a constant (what critics fitted to a scaled reward give) are
    unchanged with standardised advantages; raw, RECAP-sized advantages leave every weight at ≈ 1 (BC)."""
    advantage = torch.from_numpy(np.random.default_rng(0).normal(-0.5, 1.0, size=256).astype(np.float32))
    learner = IQL(GaussianPolicy(PolicyConfig(obs_dim=3, act_dim=2, hidden=(16,))), IQLConfig(hidden=(16,)))
    recap_sized, model_sized = learner.awr_weights(0.01 * advantage), learner.awr_weights(40.0 * advantage)
    torch.testing.assert_close(recap_sized, model_sized, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(recap_sized, torch.exp(0.3 * advantage / advantage.std()), rtol=1e-4, atol=1e-6)
    assert float(recap_sized.max() / recap_sized.min()) > 3.0  # a real tilt, whatever the units
    raw = IQL(learner.actor, IQLConfig(hidden=(16,), advantage_scale="none")).awr_weights(0.01 * advantage)
    assert float(raw.max() / raw.min()) < 1.03
    with pytest.raises(ValueError, match="advantage_scale"):
        IQLConfig(advantage_scale="rank")


def test_iql_return_scale_hand_computed():
    from evta.rl.iql import return_scale

    # two episodes, γ 0.5: rewards [1, 2] -> returns-to-go [2, 2]; [4] -> [4]: std of [2, 2, 4]
    data = Transitions(*(np.zeros((3, 1), np.float32) for _ in range(2)), np.array([1.0, 2.0, 4.0], np.float32),
                       np.zeros((3, 1), np.float32), np.zeros(3, np.float32), np.array([0, 0, 1]))
    assert return_scale(data, 0.5) == pytest.approx(np.std([2.0, 2.0, 4.0]))
    assert return_scale(dataclasses.replace(data, episodes=None), 0.5) == pytest.approx(np.std([1.0, 2.0, 4.0]))
    assert return_scale(dataclasses.replace(data, rewards=np.zeros(3, np.float32)), 0.5) == 1.0


def test_iql_actor_only_transitions_train_the_actor_not_the_critics():
    """Transitions marked actor_only (expert demos added to rollouts) leave the value and Q losses as they
    are without them, enter the actor's AWR loss, and are left out of the reward scale; concat_transitions
    keeps episodes apart and marks a whole part."""
    from evta.rl.iql import concat_transitions, return_scale

    rollouts, demos = tiny_transitions(n=32, seed=2), tiny_transitions(n=8, seed=3)
    demos = dataclasses.replace(demos, rewards=demos.rewards + 5.0)  # very different rewards: would move the critics
    joined = concat_transitions([rollouts, demos], actor_only=[False, True])
    assert len(joined) == 40 and joined.actor_only.tolist() == [False] * 32 + [True] * 8
    assert len(set(joined.episodes[:32]) & set(joined.episodes[32:])) == 0  # each transition its own episode
    np.testing.assert_array_equal(joined.critic_part().states, rollouts.states)
    assert concat_transitions([rollouts, demos]).actor_only is None  # unmarked parts: every loss
    learner = IQL(GaussianPolicy(PolicyConfig(obs_dim=3, act_dim=2, hidden=(16,))), IQLConfig(hidden=(16,)))
    both, alone = learner.losses(_batch(joined, np.arange(40))), learner.losses(_batch(rollouts, np.arange(32)))
    for key in ("value", "q"):
        torch.testing.assert_close(both[key], alone[key])
    assert float(both["actor"].detach()) != pytest.approx(float(alone["actor"].detach()))  # the demos are in the actor's loss
    unmarked = learner.losses(_batch(concat_transitions([rollouts, demos]), np.arange(40)))
    assert float(unmarked["q"].detach()) != pytest.approx(float(alone["q"].detach()))  # "all": the critics see the demos
    _, history, learner = train_iql(joined, learner.actor, IQLConfig(steps=2, hidden=(16,), gamma=0.9))
    assert learner.reward_scale == pytest.approx(return_scale(rollouts, 0.9))
    with pytest.raises(ValueError, match="actor_only"):
        train_iql(concat_transitions([demos], actor_only=[True]), learner.actor, IQLConfig(steps=1, hidden=(16,)))


def test_iql_demo_share_draws_that_fraction_of_each_batch_from_the_demos():
    from evta.rl.iql import _sampler, concat_transitions

    joined = concat_transitions([tiny_transitions(n=200, seed=2), tiny_transitions(n=10, seed=3)], demo=[False, True])
    assert joined.demo.sum() == 10 and joined.actor_only is None
    draw = _sampler(joined, IQLConfig(batch_size=64, demo_share=0.25), np.random.default_rng(0))
    for _ in range(5):
        idx = draw()
        assert len(idx) == 64 and int(joined.demo[idx].sum()) == 16
    uniform = _sampler(joined, IQLConfig(batch_size=64), np.random.default_rng(0))
    assert np.mean([joined.demo[uniform()].mean() for _ in range(50)]) < 0.1  # about 10/210 without a share
    with pytest.raises(ValueError, match="demo_share"):
        _sampler(tiny_transitions(), IQLConfig(demo_share=0.5), np.random.default_rng(0))
    with pytest.raises(ValueError, match="demo_share"):
        IQLConfig(demo_share=1.0)


def test_iql_run_does_not_depend_on_the_reward_units():
    """RECAP-sized rewards (hundredths) and ``p̂ − 1``-sized ones (tens) give the same IQL run, and with
    the default β it leaves behaviour cloning for the better action."""
    data = tiny_transitions(n=512, seed=1)
    cfg = IQLConfig(steps=100, hidden=(32,), gamma=0.0, actor_lr=3e-3, critic_lr=3e-3, value_lr=3e-3)
    actors = []
    for scale in (0.01, 40.0):
        torch.manual_seed(0)
        actor = GaussianPolicy(PolicyConfig(obs_dim=3, act_dim=2, hidden=(32,)))
        tuned, history, learner = train_iql(dataclasses.replace(data, rewards=data.rewards * scale), actor, cfg)
        assert learner.reward_scale == history[0]["reward_scale"] > 0
        actors.append(tuned(torch.from_numpy(data.states)).detach().numpy()[:, 0])
    np.testing.assert_allclose(actors[0], actors[1], atol=1e-4)
    assert actors[0].mean() > data.actions[:, 0].mean() + 0.1  # towards the best action 0.5


def test_grpo_arms_share_layouts_and_noise():
    """Two GRPO runs that differ only in the reward see the same layouts and, in their first iteration
    (the same start policy), the same rollouts; ``first_group`` continues the stream."""
    from evta.rl.baseline_rewards import recap_reward, sparse_reward
    from evta.rl.grpo import group_seeds
    from evta.rl.reward import success_step_of

    env = synthetic.RandomWalkEnv(size=6, start=3, max_steps=15)
    policy = GaussianPolicy(PolicyConfig(obs_dim=2, act_dim=1, hidden=(8,), init_log_std=-0.5))
    cfg = GRPOConfig(episodes=16, group_size=4, groups=2, lr=1e-2, seed=0)

    def recorded(reward):
        seen = []

        def fn(ep):
            seen.append((ep.meta["seed"], ep.actions.copy()))
            return reward(len(ep.actions), success_step_of(ep))
        return seen, fn

    sparse_seen, sparse_fn = recorded(sparse_reward)
    recap_seen, recap_fn = recorded(lambda n, s: recap_reward(n, s, 15))
    _, history = train_grpo(env, policy, sparse_fn, cfg)
    train_grpo(env, policy, recap_fn, cfg)
    assert [s for s, _ in sparse_seen] == [s for s, _ in recap_seen] == [x for x in group_seeds(cfg) for _ in range(4)]
    for (_, a), (_, b) in zip(sparse_seen[:8], recap_seen[:8]):  # iteration 0: the same policy
        np.testing.assert_array_equal(a, b)
    later = dataclasses.replace(cfg, first_group=2, seed=7, layout_seed=0)
    assert group_seeds(later)[:2] == group_seeds(cfg)[2:]
    # each row says how the reward ranked the groups
    assert all("group_tau_a" in row and "group_tau_a_groups" in row for row in history)
    assert all(row["group_tau_a"] in (None, 1.0) for row in history)  # sparse: successes always above


def test_ppo_starts_from_bc_weights_exactly():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    from evta.rl.ppo import PPOConfig, make_ppo
    from evta.rl.wrapper import StateObservation

    policy = GaussianPolicy(PolicyConfig(obs_dim=2, act_dim=1, hidden=(16, 16), init_log_std=-0.7))
    policy.fit_normalizer(np.array([[0.2, 0.1], [0.8, 0.9], [0.5, 0.3]], np.float32))
    with torch.no_grad():
        policy.action_net.weight.mul_(20.0)  # actions that span the clip range
    vec = DummyVecEnv([lambda: StateObservation(synthetic.RandomWalkEnv())])
    model = make_ppo(vec, policy, PPOConfig(n_steps=32, batch_size=32))
    obs = np.random.default_rng(0).uniform(0, 1, size=(50, 2)).astype(np.float32)
    sb3_actions, _ = model.predict(obs, deterministic=True)
    ours = np.clip(policy(torch.from_numpy(obs)).detach().numpy(), -1, 1)
    np.testing.assert_allclose(sb3_actions, ours, atol=1e-5)
    assert (np.abs(ours) < 0.99).any() and (np.abs(ours) >= 1.0).any()
    torch.testing.assert_close(model.policy.log_std.detach(), policy.log_std.detach())
    back = from_sb3(model.policy, policy.config)
    torch.testing.assert_close(back(torch.from_numpy(obs)), policy(torch.from_numpy(obs)), atol=1e-5, rtol=1e-5)


class _WalkReward:
    """A model-like reward on the random walk, ``scale · (x/size − 1)`` (≤ 0), or a constant ``scale · −1``."""

    def __init__(self, scale, constant=False):
        self.scale, self.constant = scale, constant

    def __call__(self, env):
        import gymnasium as gym

        scale, constant = self.scale, self.constant

        class Reward(gym.Wrapper):
            def step(self, action):
                obs, _, terminated, truncated, info = self.env.step(action)
                base = self.env.unwrapped
                r = -1.0 if constant else base.position / base.size - 1.0
                return obs, scale * r, terminated, truncated, info

        return Reward(env)


def _ppo_after_one_rollout(scale, cfg, legacy=False, constant=False, max_steps=20):
    """An SB3 PPO from a fixed start after one rollout and one ``train()`` (the same seed each call)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from evta.rl.policies import sb3_policy_kwargs, to_sb3
    from evta.rl.ppo import make_ppo, make_vec_env
    from evta.rl.wrapper import StateObservation

    torch.manual_seed(0)
    policy = GaussianPolicy(PolicyConfig(obs_dim=2, act_dim=1, hidden=(16, 16), init_log_std=-1.0))
    wrap = _WalkReward(scale, constant)
    fns = [lambda: StateObservation(wrap(synthetic.RandomWalkEnv(size=6, start=3, max_steps=max_steps)))
           for _ in range(cfg.n_envs)]
    if legacy:  # SB3 as it comes: one Adam, one clipped norm, raw rewards, bootstrapped time limits
        vec = DummyVecEnv(fns)
        vec.seed(cfg.seed)
        model = PPO("MlpPolicy", vec, learning_rate=cfg.lr, n_steps=cfg.n_steps, batch_size=cfg.batch_size,
                    n_epochs=cfg.n_epochs, max_grad_norm=0.5, target_kl=None, seed=cfg.seed,
                    policy_kwargs=sb3_policy_kwargs(policy.config))
        to_sb3(policy, model.policy)
    else:
        model = make_ppo(make_vec_env(fns, cfg), policy, cfg)
    obs = torch.from_numpy(np.random.default_rng(0).uniform(0, 1, size=(64, 2)).astype(np.float32))
    before = from_sb3(model.policy, policy.config)(obs).detach()
    model.learn(total_timesteps=cfg.n_steps * cfg.n_envs)
    return model, (from_sb3(model.policy, policy.config)(obs).detach() - before).numpy().ravel()


def test_ppo_actor_update_does_not_depend_on_the_reward_scale():
    """The goal: the change of the actor's action mean on a fixed batch after one PPO update is the same
    when the reward is multiplied by 40 (SB3 as it comes moves it by a third more or less)."""
    pytest.importorskip("stable_baselines3")
    from evta.rl.ppo import ActorCriticOptimizer, PPOConfig

    cfg = PPOConfig(n_envs=2, n_steps=128, batch_size=64, n_epochs=2, lr=1e-3, target_kl=None)
    model, small = _ppo_after_one_rollout(1.0, cfg)
    _, large = _ppo_after_one_rollout(40.0, cfg)
    assert isinstance(model.policy.optimizer, ActorCriticOptimizer)
    assert np.abs(small).max() > 1e-3  # the actor did move
    np.testing.assert_allclose(large, small, atol=1e-3 * np.abs(small).max())
    _, legacy_small = _ppo_after_one_rollout(1.0, cfg, legacy=True)
    _, legacy_large = _ppo_after_one_rollout(40.0, cfg, legacy=True)
    assert np.abs(legacy_large - legacy_small).max() > 0.1 * np.abs(legacy_small).max()


def test_ppo_actor_and_critic_are_stepped_apart():
    pytest.importorskip("stable_baselines3")
    from evta.rl.ppo import CRITIC_PREFIXES, PPOConfig

    cfg = PPOConfig(n_envs=1, n_steps=32, batch_size=32, n_epochs=1, lr=1e-4, critic_lr=1e-2, target_kl=None,
                    normalize_reward=False)
    model, _ = _ppo_after_one_rollout(40.0, cfg)
    opt = model.policy.optimizer
    named = dict(model.policy.named_parameters())
    critic = {n for n in named if n.startswith(CRITIC_PREFIXES)}
    assert critic and {id(p) for p in opt.critic_params} == {id(named[n]) for n in critic}
    assert len(opt.actor_params) + len(opt.critic_params) == len(named)
    assert opt.param_groups[0]["lr"] == 1e-4 and opt.critic.param_groups[0]["lr"] == 1e-2  # SB3's schedule
    actor_norm, critic_norm = opt.last_grad_norms
    assert critic_norm > 100 * actor_norm  # raw returns of ≈ −40·T: the critic's gradient dwarfs the actor's


@pytest.mark.parametrize("bootstrap", [False, True])
def test_ppo_time_limit_is_terminal_for_every_reward(bootstrap):
    """A constant −1 reward on walks that always hit the cap: with the cap terminal the rollout buffer holds
    exactly the env's rewards; SB3's bootstrap adds γ·V(s_T) at every truncation."""
    pytest.importorskip("stable_baselines3")
    from evta.rl.ppo import PPOConfig

    cfg = PPOConfig(n_envs=2, n_steps=24, batch_size=24, n_epochs=1, lr=1e-4, target_kl=None,
                    normalize_reward=False, bootstrap_time_limit=bootstrap)
    model, _ = _ppo_after_one_rollout(1.0, cfg, constant=True, max_steps=2)  # 2 steps from 3 never reach 0 or 6
    rewards = model.rollout_buffer.rewards
    if bootstrap:
        assert (np.abs(rewards + 1.0) > 1e-6).sum() >= 10  # every second step is a truncation
    else:
        np.testing.assert_array_equal(rewards, -1.0)
        assert model.rollout_buffer.episode_starts.sum() >= 20  # and each cap ended the episode


# ---------------------------------------------------------------------- evta rl on MetaWorld (state only)
@pytest.mark.metaworld
@pytest.mark.parametrize("reward,algo", [("sparse", "grpo"), ("evta", "ppo"), ("recap", "iql")])
def test_evta_rl_smoke(tmp_path, reward, algo):
    pytest.importorskip("metaworld")
    from evta.cli import main

    args = ["rl", "--task", "reach-v3", "--reward", reward, "--algo", algo, "--episodes", "16", "--seed", "0",
            "--out", str(tmp_path / "cell"), "--num-demos", "1", "--bc-epochs", "5", "--max-steps", "25",
            "--eval-episodes", "2", "--curve-points", "2", "--iql-steps", "20", "--bc-dir", str(tmp_path / "bc")]
    # each algorithm's own options (--<algo>-<field>) reach the config the run used
    options = {"grpo": ["--grpo-advantage", "step"], "ppo": ["--ppo-gamma", "1", "--ppo-gae-lambda", "0.9"],
               "iql": ["--iql-beta", "1.5"]}[algo]
    args += options
    if reward == "evta":
        from evta.models.reward_model import ModelConfig, RewardModel

        model = RewardModel(ModelConfig(obs_spec={"state": {"kind": "vector", "shape": [39]}},
                                        text_encoder="hash", d_model=16, n_layers=1, n_heads=2))
        model.save_pretrained(tmp_path / "rm")
        args += ["--reward-model", str(tmp_path / "rm")]
    assert main(args) == 0
    metrics = json.loads((tmp_path / "cell" / "metrics.json").read_text())
    assert metrics["reward"] == reward and metrics["algo"] == algo
    expected = {"grpo": {"advantage": "step", "episodes": 16}, "ppo": {"gamma": 1.0, "gae_lambda": 0.9, "episodes": 16},
                "iql": {"beta": 1.5, "steps": 20}}[algo]
    assert {k: metrics["config"][k] for k in expected} == expected
    assert metrics["reward_spec"]["kind"] == reward
    assert 0.0 <= metrics["final_success"] <= 1.0 and len(metrics["final_outcomes"]) == 2
    assert metrics["curve"][0]["eval_success"] == metrics["bc_success"]
    assert (tmp_path / "cell" / "curve.png").stat().st_size > 0
    assert (tmp_path / "cell" / "policy" / "policy.safetensors").exists()
    if algo == "grpo":  # MetaWorld reports obj_to_target: each row ranks the groups' failures by it
        assert all("group_tau_a" in row and "group_closeness_groups" in row for row in metrics["history"])


def test_evta_rl_rejects_missing_reward_model(tmp_path):
    from evta.cli import main

    assert main(["rl", "--task", "reach-v3", "--reward", "evta", "--algo", "grpo", "--out", str(tmp_path)]) == 1


def test_iql_transitions_from_relabelled_store(tmp_path):
    from evta.data.store import EpisodeStore
    from evta.rl.iql import transitions_from_store
    from evta.rl.relabel import relabel_with

    store = EpisodeStore(tmp_path / "s")
    episodes, _ = synthetic.make_dataset(4, seed=2)
    for ep in episodes:
        store.append(ep)
    out = relabel_with(store, tmp_path / "r.jsonl",
                       lambda ep: (None, np.arange(len(ep.actions), dtype=np.float32)), {"model": "count"})
    data = transitions_from_store(store, out)
    assert len(data) == sum(len(ep.actions) for ep in episodes)
    np.testing.assert_array_equal(data.rewards[:len(episodes[0].actions)], np.arange(len(episodes[0].actions)))
    np.testing.assert_array_equal(data.next_states[0], episodes[0].observations["state"][1])
    assert data.dones.sum() == sum(ep.success for ep in episodes)
    with pytest.raises(ValueError, match="no rewards"):
        transitions_from_store(store, {0: np.zeros(len(episodes[0].actions))})


def test_grpo_kl_early_stop_limits_updates():
    from evta.rl.baseline_rewards import recap_reward
    from evta.rl.reward import success_step_of

    env = synthetic.RandomWalkEnv(size=6, start=3, max_steps=20)
    policy = GaussianPolicy(PolicyConfig(obs_dim=2, act_dim=1, hidden=(16,), init_log_std=-0.5))
    cfg = GRPOConfig(episodes=32, group_size=4, groups=2, lr=1e-1, minibatch=8, target_kl=1e-9, seed=0)
    _, history = train_grpo(env, policy, lambda ep: recap_reward(len(ep.actions), success_step_of(ep), 20), cfg)
    # the first minibatch is on-policy (KL 0) and updates; every later one is past the limit
    assert [h["updates"] for h in history] == [1] * 4


def test_every_rl_cell_option_comes_from_its_config():
    import argparse
    import dataclasses

    import pytest as _pytest

    from evta.cli import rl as rl_cli
    from evta.rl import run as rl_run

    parser = argparse.ArgumentParser()
    rl_cli.add_arguments(parser)
    given = ["--task", "push-v3", "--reward", "sparse", "--algo", "grpo", "--out", "x", "--sigma", "0.2",
             "--curve-eval-episodes", "5", "--eval-episodes", "10"]
    args = parser.parse_args(given)
    cfg = rl_cli.dataclass_from_args(rl_run.CellConfig, args)
    for field in dataclasses.fields(rl_run.CellConfig):
        assert hasattr(args, field.name), field.name  # every field is an option
    assert (cfg.sigma, cfg.curve_eval_episodes, cfg.eval_episodes) == (0.2, 5, 10)
    assert cfg.num_demos == rl_run.TASK_PRESETS["push-v3"]["num_demos"]  # None -> the task preset
    with _pytest.raises(SystemExit):  # required options stay required
        parser.parse_args(["--task", "push-v3"])
    with _pytest.raises(ValueError, match="curve-eval-episodes"):
        rl_run.CellConfig(task="push-v3", reward="sparse", algo="grpo", out="x", eval_episodes=4, curve_eval_episodes=5)


def test_bc_cache_is_shared_not_overwritten(tmp_path):
    """A shared --bc-dir: another evaluation of the same start reuses it and leaves it as stored; another start
    (demos, BC epochs, episode cap) is refused by name, and nothing stored changes."""
    from evta.rl import run as rl_run

    def cfg(**kw):
        base = dict(task="reach-v3", reward="sparse", algo="grpo", out=str(tmp_path / "cell"), num_demos=1,
                    bc_epochs=2, max_steps=20, eval_episodes=2, bc_dir=str(tmp_path / "bc"))
        return rl_run.CellConfig(**{**base, **kw})

    _, meta = rl_run.load_or_train_bc(cfg())
    stored = {p.name: p.read_bytes() for p in (tmp_path / "bc").iterdir()}
    assert meta["eval"]["episodes"] == 2
    _, other = rl_run.load_or_train_bc(cfg(eval_episodes=3))  # the same start, evaluated on 3 seeds
    assert other["eval"]["episodes"] == 3 and other["key"]["eval_episodes"] == 3 and other["train"] == meta["train"]
    assert {p.name: p.read_bytes() for p in (tmp_path / "bc").iterdir()} == stored
    with pytest.raises(ValueError, match=r"bc\.json.*bc_epochs 2 there, 3 asked"):
        rl_run.load_or_train_bc(cfg(bc_epochs=3))
    assert {p.name: p.read_bytes() for p in (tmp_path / "bc").iterdir()} == stored
    assert json.loads((tmp_path / "bc" / "bc.json").read_text())["key"]["eval_episodes"] == 2
