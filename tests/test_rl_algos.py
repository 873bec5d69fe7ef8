"""BC, GRPO, IQL, PPO-from-BC, and `evta rl` smoke runs, all with tiny budgets."""

from __future__ import annotations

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
    # step mode: returns-to-go [2, 1] and [0] pooled: mean 1, std sqrt(2/3)
    step = step_group_advantages([np.array([1.0, 1.0]), np.array([0.0])])
    np.testing.assert_allclose(step[0], np.array([1.0, 0.0]) / np.sqrt(2 / 3), atol=1e-6)
    np.testing.assert_allclose(step[1], np.array([-1.0]) / np.sqrt(2 / 3), atol=1e-6)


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
    learner = IQL(actor, IQLConfig(hidden=(16,), critic_lr=1e-2, value_lr=1e-2, actor_lr=1e-2))
    batch = _batch(data, np.arange(len(data)))
    before = {k: float(v) for k, v in learner.losses(batch).items()}
    learner.update(batch)
    after = {k: float(v) for k, v in learner.losses(batch).items()}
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


# ---------------------------------------------------------------------- evta rl on MetaWorld (state only)
@pytest.mark.metaworld
@pytest.mark.parametrize("reward,algo", [("sparse", "grpo"), ("evta", "ppo"), ("recap", "iql")])
def test_evta_rl_smoke(tmp_path, reward, algo):
    pytest.importorskip("metaworld")
    from evta.cli import main

    args = ["rl", "--task", "reach-v3", "--reward", reward, "--algo", algo, "--episodes", "16", "--seed", "0",
            "--out", str(tmp_path / "cell"), "--num-demos", "1", "--bc-epochs", "5", "--max-steps", "25",
            "--eval-episodes", "2", "--curve-points", "2", "--iql-steps", "20", "--bc-dir", str(tmp_path / "bc")]
    if reward == "evta":
        from evta.models.reward_model import ModelConfig, RewardModel

        model = RewardModel(ModelConfig(obs_spec={"state": {"kind": "vector", "shape": [39]}},
                                        text_encoder="hash", d_model=16, n_layers=1, n_heads=2))
        model.save_pretrained(tmp_path / "rm")
        args += ["--reward-model", str(tmp_path / "rm")]
    assert main(args) == 0
    metrics = json.loads((tmp_path / "cell" / "metrics.json").read_text())
    assert metrics["reward"] == reward and metrics["algo"] == algo
    assert 0.0 <= metrics["final_success"] <= 1.0 and len(metrics["final_outcomes"]) == 2
    assert metrics["curve"][0]["eval_success"] == metrics["bc_success"]
    assert (tmp_path / "cell" / "curve.png").stat().st_size > 0
    assert (tmp_path / "cell" / "policy" / "policy.safetensors").exists()


def test_evta_rl_rejects_missing_reward_model(tmp_path):
    from evta.cli import main

    assert main(["rl", "--task", "reach-v3", "--reward", "evta", "--algo", "grpo", "--out", str(tmp_path)]) == 1


def test_iql_transitions_from_relabelled_store(tmp_path):
    from evta.rl.iql import transitions_from_store
    from evta.rl.relabel import relabel_with
    from evta.store import EpisodeStore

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
