"""The reward transform, baseline rewards and streaming, resumable relabelling."""

from __future__ import annotations

import gc
import json
import weakref

import numpy as np
import pytest

from evta.data.store import EpisodeStore
from evta.rl.baseline_rewards import BaselineRewardWrapper, recap_reward, sparse_reward
from evta.rl.relabel import load_rewards, read_rewards, relabel, relabel_with
from evta.rl.reward import dense_reward, step_reward

synthetic = pytest.importorskip("evta.envs.synthetic")


def test_dense_reward_hand_computed():
    p = np.array([0.2, 0.5, 0.9, 0.7, 0.4])
    np.testing.assert_allclose(dense_reward(p), [-0.8, -0.5, -0.1, -0.3, -0.6], atol=1e-6)
    np.testing.assert_allclose(dense_reward(p, success_step=2), [-0.8, -0.5, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(dense_reward(p, success_step=4), [-0.8, -0.5, -0.1, -0.3, 0.0], atol=1e-6)
    assert step_reward(0.3, success=False) == pytest.approx(-0.7)
    assert step_reward(0.3, success=True) == 0.0
    assert step_reward(0.3, success=False, after_success=True) == 0.0
    with pytest.raises(ValueError, match="success_step"):
        dense_reward(p, success_step=5)
    with pytest.raises(ValueError, match="probabilities"):
        dense_reward(np.array([0.5, 1.5]))


def test_baseline_rewards_hand_computed():
    np.testing.assert_array_equal(sparse_reward(4, 3), [0, 0, 0, 1])
    np.testing.assert_array_equal(sparse_reward(4, None), [0, 0, 0, 0])
    # max_steps 4, penalty 4: normaliser 8
    np.testing.assert_allclose(recap_reward(3, 2, max_steps=4), [-1 / 8, -1 / 8, 0.0])
    np.testing.assert_allclose(recap_reward(4, None, max_steps=4), [-1 / 8, -1 / 8, -1 / 8, -5 / 8])
    assert recap_reward(4, None, max_steps=4).sum() == pytest.approx(-1.0)  # the worst return is -1


def test_baseline_wrapper_matches_offline():
    for kind in ("sparse", "recap"):
        env = BaselineRewardWrapper(synthetic.RandomWalkEnv(max_steps=40), kind, max_steps=40)
        for seed in range(8):
            env.reset(seed=seed)
            rewards, done = [], False
            while not done:
                _, r, term, trunc, info = env.step(np.zeros(1, np.float32))
                rewards.append(r)
                done = term or trunc
            succ = len(rewards) - 1 if info["success"] else None
            offline = sparse_reward(len(rewards), succ) if kind == "sparse" else recap_reward(len(rewards), succ, 40)
            np.testing.assert_allclose(rewards, offline, atol=1e-6)


def tiny_model():
    import torch

    from evta.models.reward_model import RewardModel
    torch.manual_seed(0)
    ep, _ = synthetic.rollout(synthetic.RandomWalkEnv(), seed=0)
    model = RewardModel.for_episodes([ep], obs_set="privileged", text_encoder="hash", d_model=32, n_layers=1,
                                     n_heads=2)
    model.fit_normalizer("state", np.array([0.5, 0.5]), np.array([0.2, 0.3]))
    return model.eval()


@pytest.fixture()
def store(tmp_path):
    s = EpisodeStore(tmp_path / "store")
    episodes, _ = synthetic.make_dataset(6, seed=3)
    for ep in episodes:
        s.append(ep, source="synthetic", round=0)
    return s


def test_relabel_matches_predict_and_resumes(tmp_path, store):
    model = tiny_model()
    out = relabel(model, store, tmp_path / "rewards.jsonl", model_name="m")
    rows = list(read_rewards(out))
    assert [r["id"] for r in rows] == list(range(len(store)))
    for row in rows:
        ep = store[row["id"]]
        p = model.predict(ep)
        np.testing.assert_allclose(row["success_probability"], p, atol=1e-6)
        succ = ep.num_frames - 2 if ep.success else None
        np.testing.assert_allclose(row["reward"], dense_reward(p[1:], succ), atol=1e-6)
    full = out.read_bytes()
    # a writer killed mid-line: two complete episodes and a torn third line
    lines = full.split(b"\n")
    (tmp_path / "partial.jsonl").write_bytes(b"\n".join(lines[:3]) + b"\n" + lines[3][:25])
    calls = []
    relabel_with(store, tmp_path / "partial.jsonl",
                 lambda ep: (calls.append(ep.meta["episode_id"]), (None, np.zeros(ep.num_frames - 1)))[1],
                 json.loads(lines[0]) | {})
    assert calls == [2, 3, 4, 5]  # resumed after the two committed episodes
    assert sorted(load_rewards(tmp_path / "partial.jsonl")) == list(range(len(store)))
    with pytest.raises(ValueError, match="another run"):
        relabel(model, store, out, model_name="other")


def test_relabel_streams_one_episode_at_a_time(tmp_path, store):
    alive: list[weakref.ref] = []

    def reward_fn(ep):
        gc.collect()
        assert sum(r() is not None for r in alive) == 0  # the previous episode is gone
        alive.append(weakref.ref(ep.observations["state"]))
        return None, np.zeros(ep.num_frames - 1, np.float32)

    relabel_with(store, tmp_path / "r.jsonl", reward_fn, {"model": "zeros"})
    assert len(alive) == len(store)


def test_relabel_cli(tmp_path, store):
    from evta.cli import main

    model = tiny_model()
    model.save_pretrained(tmp_path / "model")
    out = tmp_path / "cli.jsonl"
    assert main(["relabel", "--model", str(tmp_path / "model"), "--store", str(store.root), "--out", str(out)]) == 0
    assert len(load_rewards(out)) == len(store)
    assert main(["relabel", "--model", str(tmp_path / "missing"), "--store", str(store.root),
                 "--out", str(out)]) == 1


def test_one_reward_spec_per_episode_and_per_step(tmp_path):
    """:class:`RewardSpec`: the same reward for a finished episode and step by step through the env, for a
    baseline and for a model (loaded from its directory or given), with what it renders and records."""
    from evta.rl.reward import REWARDS, RewardSpec, episode_rewards

    assert REWARDS == ("sparse", "recap", "mc", "progress", "evta", "evta_soft")
    ep, _ = synthetic.rollout(synthetic.RandomWalkEnv(max_steps=40), seed=1)
    success = len(ep.actions) - 1 if ep.success else None
    np.testing.assert_allclose(RewardSpec("recap", 40).episode(ep), recap_reward(len(ep.actions), success, 40))
    assert RewardSpec("sparse", 40).describe() == {"kind": "sparse", "model": None, "obs_set": None,
                                                    "transform": "sparse"}
    model = tiny_model()
    model.save_pretrained(tmp_path / "rm")
    for spec in (RewardSpec("evta", 40, model_dir=str(tmp_path / "rm"), obs_set="privileged"),
                 RewardSpec("evta", 40, model=model)):
        assert (spec.cameras, spec.obs_set, spec.describe()["transform"]) == ((), "privileged", "p-1")
        expected = episode_rewards(model, ep)[1]
        np.testing.assert_allclose(spec.episode(ep), expected, atol=1e-5)
        env = spec.wrap(synthetic.RandomWalkEnv(max_steps=40))  # online: the same rewards, step by step
        env.reset(seed=1)
        online = [env.step(a)[1] for a in ep.actions]
        np.testing.assert_allclose(online, expected, atol=1e-5)
    with pytest.raises(ValueError, match="unknown 'dense'"):
        RewardSpec("dense", 40)
    with pytest.raises(ValueError, match="needs a reward model directory"):
        RewardSpec("evta", 40)
