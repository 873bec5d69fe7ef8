"""The validation split: by episode (per task and outcome) or by whole initial layouts."""

import dataclasses

import numpy as np
import pytest
import torch

from evta.data.episode import Episode
from evta.data.layouts import episode_layout, metaworld_layout
from evta.training.config import TrainConfig
from evta.training.source import EpisodeSource
from evta.training.trainer import train
from evta.training.validation import split_validation


def _episode(task, layout, success, frames=6, state=None):
    obs = {"state": state if state is not None else np.zeros((frames, 3), np.float32)}
    meta = {} if layout is None else {"layout": layout}
    return Episode(task=task, observations=obs, success=success, meta=meta)


def _layout_episodes():
    rng = np.random.default_rng(0)
    episodes = []
    for task, n_layouts in (("open the drawer", 12), ("press the button", 30)):
        for layout in range(n_layouts):  # a few layouts repeat, as MT1's do
            for _ in range(int(rng.integers(1, 4))):
                episodes.append(_episode(task, layout, bool(rng.random() < 0.5)))
    return episodes


def test_a_layout_split_keeps_every_validation_layout_out_of_training():
    episodes = _layout_episodes()
    source = EpisodeSource(episodes)
    train_ids, val_ids = split_validation(source, 0.2, seed=0, by="layout")
    assert sorted(train_ids + val_ids) == list(range(len(episodes)))
    key = [episode_layout(ep) for ep in episodes]
    assert {key[i] for i in train_ids}.isdisjoint({key[i] for i in val_ids})
    for task in ("open the drawer", "press the button"):
        n = sum(ep.task == task for ep in episodes)
        held = sum(episodes[i].task == task for i in val_ids)
        assert held >= 1 and abs(held - 0.2 * n) <= 2  # whole layouts of at most 3 episodes each
    # the same seed gives the same split; another seed another one
    assert split_validation(source, 0.2, seed=0, by="layout") == (train_ids, val_ids)
    assert split_validation(source, 0.2, seed=1, by="layout")[1] != val_ids
    # the episode split does share layouts between the two sides here (what the layout split is for)
    _, by_episode = split_validation(source, 0.2, seed=0)
    trained = {key[i] for i in set(range(len(episodes))) - set(by_episode)}
    assert any(key[i] in trained for i in by_episode)


def test_a_metaworld_layout_is_read_from_the_stored_state_of_the_first_frame():
    from evta.envs.metaworld import MetaWorldEnv

    env = MetaWorldEnv("push-v3", cameras=(), max_steps=10, seed=0, layouts="fresh")
    episodes, layouts = [], []
    for seed in range(6):
        obs, _ = env.reset(seed=seed % 3)  # three layouts, each twice
        obs2, *_ = env.step(np.zeros(4, np.float32))
        episodes.append(_episode("push the puck", None, seed % 2 == 0, state=np.stack([obs["state"], obs2["state"]])))
        layouts.append(metaworld_layout(obs["state"]))
    env.close()
    assert len(set(layouts)) == 3
    assert [episode_layout(ep) for ep in episodes] == [("push the puck", lay) for lay in layouts]
    train_ids, val_ids = split_validation(EpisodeSource(episodes), 0.34, seed=0, by="layout")
    assert len(val_ids) == 2 and layouts[val_ids[0]] == layouts[val_ids[1]]


def test_a_layout_split_without_a_layout_names_the_episode():
    episodes = [_episode("press the button", None, i % 2 == 0) for i in range(4)]
    episodes[2].name = "rollout-7"
    with pytest.raises(ValueError, match="rollout-7.*layout"):
        split_validation(EpisodeSource(episodes[2:] + episodes[:2]), 0.25, seed=0, by="layout")
    with pytest.raises(ValueError, match="by must be one of"):
        split_validation(EpisodeSource(episodes), 0.25, seed=0, by="task")
    with pytest.raises(ValueError, match="val_split"):
        TrainConfig(val_split="task")


def test_training_holds_out_whole_layouts_and_records_the_choice(tmp_path):
    from evta.envs.synthetic import make_dataset

    torch.set_num_threads(1)
    walks = make_dataset(24, seed=3)[0]
    for i, ep in enumerate(walks):
        ep.meta["layout"] = i // 3
    fields = set(TrainConfig().to_dict())  # the nested configs' fields too
    cfg = TrainConfig(method="td", epochs=1, text_encoder="hash", d_model=32, n_layers=1, progress_bar=False,
                      val_fraction=0.25, val_split="layout", out_dir=str(tmp_path / "run"),
                      **({"obs_set": "privileged"} if "obs_set" in fields else {}))
    log = train(walks, cfg).training_log
    assert log["config"]["val_split"] == "layout"
    _, val_ids = split_validation(EpisodeSource(walks), 0.25, cfg.seed, "layout")
    assert log["val_episodes"] == len(val_ids) and len(val_ids) % 3 == 0  # whole layouts of three episodes
    assert {walks[i].meta["layout"] for i in val_ids}.isdisjoint(
        {walks[i].meta["layout"] for i in range(len(walks)) if i not in val_ids})
    # a run trained with the episode split is not resumed as a layout-split one, and a log from before the
    # option reads as the episode split
    assert cfg.resume_differences({**log["config"], "val_split": "episode"}) == {"val_split": ("episode", "layout")}
    logged = {k: v for k, v in log["config"].items() if k != "val_split"}
    assert dataclasses.replace(cfg, val_split="episode").resume_differences(logged) == {}


def test_a_layout_recorded_as_a_tuple_survives_the_store(tmp_path):
    from evta.data.store import EpisodeStore, open_store

    episodes = _layout_episodes()[:30]
    for ep in episodes:
        ep.meta["layout"] = ("init state", ep.meta["layout"], (0.5, 0.25))  # JSON gives lists back
    store = EpisodeStore(tmp_path / "store")
    for ep in episodes:
        store.append(ep)
    stored = EpisodeSource(open_store(tmp_path / "store"))
    assert [episode_layout(stored[i]) for i in range(len(episodes))] == [episode_layout(ep) for ep in episodes]
    assert split_validation(stored, 0.2, seed=0, by="layout") == split_validation(EpisodeSource(episodes), 0.2,
                                                                                  seed=0, by="layout")


def test_a_layout_split_of_a_store_reads_the_state_without_decoding_the_images(tmp_path, monkeypatch):
    from evta.data import store as store_module
    from evta.data.store import EpisodeStore, open_store

    rng = np.random.default_rng(1)
    episodes = []
    for i in range(12):
        state = np.zeros((5, 39), np.float32)
        state[:, 36:39] = i // 2  # six goal positions, each twice
        episodes.append(Episode(task="push the puck", success=i % 3 == 0, name=f"ep{i}", observations={
            "corner": rng.integers(0, 256, (5, 8, 8, 3), dtype=np.uint8), "state": state}))
    store = EpisodeStore(tmp_path / "store")
    store.extend(episodes)
    stored = open_store(tmp_path / "store")
    decoded = []
    real = store_module.episode_from_bytes
    monkeypatch.setattr(store_module, "episode_from_bytes",
                        lambda data, where, keys=None: decoded.append(keys) or real(data, where, keys))
    split = split_validation(EpisodeSource(stored), 0.34, seed=0, by="layout")
    assert decoded == [("state",)] * len(episodes)  # every episode read for its state alone
    assert split == split_validation(EpisodeSource(episodes), 0.34, seed=0, by="layout")
    # the partial read gives exactly the stored arrays of the keys asked for, and names what is missing
    part = stored.read(3, keys=("state",))
    assert set(part.observations) == {"state"} and np.array_equal(part.observations["state"], episodes[3].observations["state"])
    assert part.success == episodes[3].success and part.name == "ep3"
    with pytest.raises(KeyError, match=r"000003\.npz \(episode 3\).*'proprio'.*it stores \['corner', 'state'\]"):
        stored.read(3, keys=("proprio",))
