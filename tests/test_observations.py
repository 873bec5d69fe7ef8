"""Observation sets: which keys a model reads, recorded in its checkpoint, shared by every model that
reads observations (training, soft targets, scoring), and no clock among them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from evta import Episode, EpisodeStore  # noqa: E402
from evta.data.observations import (  # noqa: E402
    DEFAULT_OBS_SET,
    OBS_SETS,
    infer_obs_set,
    select_keys,
    select_observations,
)
from evta.models.base import CheckpointError  # noqa: E402
from evta.models.reward_model import ModelConfig, RewardModel  # noqa: E402
from evta.training import TrainConfig, train  # noqa: E402

H = 16
CAMERAS = ["corner", "gripperPOV"]
METAWORLD_SPEC = {"corner": {"kind": "image", "shape": [H, H, 3]}, "gripperPOV": {"kind": "image", "shape": [H, H, 3]},
                  "proprio": {"kind": "vector", "shape": [4]}, "state": {"kind": "vector", "shape": [39]}}


def metaworld_like(seed: int, frames: int = 12, success: bool | None = None, name: str | None = None) -> Episode:
    """Two cameras, the 39-d state and ``proprio`` = state[0:4], as MetaWorld episodes carry them."""
    rng = np.random.default_rng(seed)
    state = rng.standard_normal((frames, 39)).astype(np.float32)
    return Episode(task="push the puck to the goal", success=bool(seed % 2) if success is None else success,
                   observations={"corner": rng.integers(0, 256, (frames, H, H, 3), dtype=np.uint8),
                                 "gripperPOV": rng.integers(0, 256, (frames, H, H, 3), dtype=np.uint8),
                                 "state": state, "proprio": state[:, :4].copy()},
                   name=name or f"mw{seed}")


def tiny_cfg(**over) -> TrainConfig:
    settings = dict(epochs=1, batch_size=8, chunk=4, text_encoder="hash", d_model=16, n_layers=1, progress_bar=False)
    settings.update(over)
    return TrainConfig(**settings)


@pytest.fixture(scope="module")
def default_model() -> RewardModel:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    return train([metaworld_like(i) for i in range(4)], tiny_cfg())


# ---------------------------------------------------------------------------------------------- the sets
def test_each_set_selects_its_keys_on_a_metaworld_spec() -> None:
    assert DEFAULT_OBS_SET == "cameras+proprio" and OBS_SETS == ("cameras+proprio", "cameras", "privileged")
    assert select_keys(METAWORLD_SPEC, "cameras+proprio") == ["corner", "gripperPOV", "proprio"]
    assert select_keys(METAWORLD_SPEC, "cameras") == ["corner", "gripperPOV"]
    assert select_keys(METAWORLD_SPEC, "privileged") == ["corner", "gripperPOV", "proprio", "state"]
    assert select_keys(METAWORLD_SPEC) == select_keys(METAWORLD_SPEC, DEFAULT_OBS_SET)
    # proprio alone (a camera-less robot) is the default set too
    assert select_keys({"proprio": METAWORLD_SPEC["proprio"]}) == ["proprio"]
    assert infer_obs_set({k: METAWORLD_SPEC[k] for k in CAMERAS}) == "cameras"
    assert infer_obs_set({k: METAWORLD_SPEC[k] for k in [*CAMERAS, "proprio"]}) == "cameras+proprio"
    assert infer_obs_set(METAWORLD_SPEC) == "privileged"
    assert infer_obs_set({"state": METAWORLD_SPEC["state"]}) == "privileged"


def test_sets_that_cannot_be_read_name_the_episode_its_keys_and_the_way_out() -> None:
    state_only = {"state": {"kind": "vector", "shape": [2]}}
    with pytest.raises(ValueError, match=r"^walk 3: .*obs_set 'cameras\+proprio' cannot be read.*'proprio'.*"
                                         r"\[state \(vector \[2\]\)\].*obs_set='privileged'"):
        select_keys(state_only, "cameras+proprio", where="walk 3")
    with pytest.raises(ValueError, match=r"obs_set 'cameras' cannot be read.*no(ne)? .*obs_set='privileged'"):
        select_keys(state_only, "cameras")
    assert select_keys(state_only, "privileged") == ["state"]
    no_proprio = {k: METAWORLD_SPEC[k] for k in [*CAMERAS, "state"]}
    with pytest.raises(ValueError, match=r"'proprio'.*obs_set='cameras'.*obs_set='privileged'"):
        select_keys(no_proprio)
    with pytest.raises(ValueError, match=r"unknown observation set 'everything'"):
        select_keys(METAWORLD_SPEC, "everything")


def test_model_config_records_a_set_that_matches_its_spec() -> None:
    with pytest.raises(ValueError, match=r"\['state'\] are not part of obs_set 'cameras\+proprio'"):
        ModelConfig(obs_spec=METAWORLD_SPEC, obs_set="cameras+proprio")
    with pytest.raises(ValueError, match="unknown observation set"):
        ModelConfig(obs_spec=METAWORLD_SPEC, obs_set="all")
    assert ModelConfig(obs_spec=METAWORLD_SPEC).obs_set == "privileged"  # inferred from the keys
    assert ModelConfig(obs_spec=METAWORLD_SPEC, obs_set="privileged").protocol()["obs_set"] == "privileged"


# ---------------------------------------------------------------------------------------------- training
def test_the_default_model_reads_cameras_and_proprio_never_state(default_model: RewardModel) -> None:
    model = default_model
    assert model.config.obs_set == "cameras+proprio"
    assert model.observation_keys == ["corner", "gripperPOV", "proprio"]
    assert "state" not in model.config.obs_spec
    assert not any("state" in name for name in model.state_dict())  # no encoder or normaliser for it
    ep = metaworld_like(11)
    scrambled = Episode(task=ep.task, success=ep.success, name="scrambled", observations={
        **ep.observations, "state": np.full_like(ep.observations["state"], 1e3)})
    without = Episode(task=ep.task, success=ep.success, name="without-state", observations={
        k: v for k, v in ep.observations.items() if k != "state"})
    p = model.predict(ep)
    np.testing.assert_array_equal(p, model.predict(scrambled))
    np.testing.assert_array_equal(p, model.predict(without))
    with pytest.raises(ValueError, match=r"'mw11-no-proprio'.*reads 'proprio', which the episode lacks.*"
                                         r"obs_set is 'cameras\+proprio'"):
        model.predict(Episode(task=ep.task, success=ep.success, name="mw11-no-proprio", observations={
            k: v for k, v in ep.observations.items() if k != "proprio"}))


def test_training_from_a_store_selects_from_the_index_and_names_bad_files(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "store")
    for i in range(3):
        store.append(metaworld_like(i), source="test", seed=i)
    torch.manual_seed(0)
    model = train(store, tiny_cfg(obs_set="cameras"))
    assert model.observation_keys == CAMERAS and model.config.obs_set == "cameras"
    walks = EpisodeStore(tmp_path / "walks")
    walks.append(Episode(task="walk", success=True, observations={"state": np.zeros((6, 2), np.float32)}))
    with pytest.raises(ValueError, match=r"walks/episodes/000000\.npz \(episode 0\).*cannot be read.*"
                                         r"\[state \(vector \[2\]\)\].*obs_set='privileged'"):
        train(walks, tiny_cfg())


def test_obs_set_is_recorded_and_a_mismatch_refused_on_load(default_model: RewardModel, tmp_path: Path) -> None:
    default_model.save_pretrained(tmp_path / "m")
    header = json.loads((tmp_path / "m" / "config.json").read_text())
    assert header["config"]["obs_set"] == "cameras+proprio"
    loaded = RewardModel.from_pretrained(tmp_path / "m", expect={"obs_set": "cameras+proprio", "window": 5})
    assert loaded.observation_keys == default_model.observation_keys
    with pytest.raises(CheckpointError, match=r"protocol mismatch on 'obs_set'.*'cameras\+proprio'.*'privileged'"):
        RewardModel.from_pretrained(tmp_path / "m", expect={"obs_set": "privileged"})


def _drop_recorded_set(directory: Path) -> None:
    from safetensors import safe_open
    from safetensors.torch import save

    path = directory / "model.safetensors"
    with safe_open(str(path), framework="pt") as fh:
        header = json.loads(fh.metadata()["evta"])
        weights = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 - safe_open is not iterable
    del header["config"]["obs_set"]
    path.write_bytes(save(weights, metadata={"evta": json.dumps(header)}))


def test_a_checkpoint_without_a_recorded_set_gets_the_one_its_keys_imply(tmp_path: Path) -> None:
    for spec, implied in ((METAWORLD_SPEC, "privileged"), ({k: METAWORLD_SPEC[k] for k in CAMERAS}, "cameras")):
        model = RewardModel(ModelConfig(obs_spec=spec, text_encoder="hash", d_model=16, n_layers=1,
                                        conv_channels=(8, 8)))
        model.save_pretrained(tmp_path / implied)
        _drop_recorded_set(tmp_path / implied)
        assert RewardModel.from_pretrained(tmp_path / implied, expect={"obs_set": implied}).config.obs_set == implied


# ---------------------------------------------------------------------------------------------- no clock
def test_no_clock_reaches_the_model(default_model: RewardModel) -> None:
    """The same window content placed at other absolute times of a longer episode scores the same: the
    model's only positions are those inside the window (and its inputs are the set's keys)."""
    model = default_model
    assert tuple(model.frame_position.shape) == (model.window + 1, model.config.d_model)
    short, long_ = metaworld_like(20, frames=14), metaworld_like(21, frames=40)
    span = slice(2, 11)  # window of anchor 10: frames 2, 4, 6, 8, 10
    for k in long_.observations:
        long_.observations[k][27:36] = short.observations[k][span]
    p_short = model.predict(short, anchors=np.array([10]))
    p_long = model.predict(long_, anchors=np.array([35]))
    np.testing.assert_allclose(p_short, p_long, rtol=0, atol=1e-6)
    # the same holds for another outcome, name and target: the model reads none of them
    relabelled = Episode(task=long_.task, observations=long_.observations, success=not long_.success, name="other")
    np.testing.assert_allclose(model.predict(relabelled, anchors=np.array([35])), p_long, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------------------------- other readers
def test_augment_with_the_default_set_ignores_state(tmp_path: Path) -> None:
    pytest.importorskip("sklearn")
    from evta.training.augment import augment_store

    def store(path: Path, state: list[float]) -> Path:
        s = EpisodeStore(path)
        for i, centre in enumerate([1.0, 1.0, 1.0, 0.9, 0.2, -0.8]):
            ep = metaworld_like(i, frames=6, success=i < 3)
            obs = dict(ep.observations)
            obs["proprio"] = np.full((6, 4), centre, np.float32)
            obs["state"] = np.full((6, 39), 50.0 * state[i], np.float32)
            s.append(Episode(task=ep.task, observations=obs, success=ep.success, meta={"env_name": "push-v3"}))
        return path

    # the privileged state ranks the failures as proprio does in one store, the other way round in the other
    a = store(tmp_path / "a", [1.0, 1.0, 1.0, 0.9, 0.2, -0.8])
    b = store(tmp_path / "b", [1.0, 1.0, 1.0, -0.8, 0.2, 0.9])
    default_a = augment_store(a, tmp_path / "a-soft", encoder="state")
    default_b = augment_store(b, tmp_path / "b-soft", encoder="state")
    assert default_a["options"]["obs_set"] == "cameras+proprio"
    targets = [[r["target"] for r in rep["assignments"]] for rep in (default_a, default_b)]
    assert targets[0] == targets[1] and targets[0][3] > targets[0][4] > targets[0][5]
    privileged = augment_store(b, tmp_path / "b-priv", encoder="state", obs_set="privileged")
    assert [r["target"] for r in privileged["assignments"]] != targets[1]
    picked = select_observations(metaworld_like(0), "cameras+proprio")
    assert sorted(picked.observations) == ["corner", "gripperPOV", "proprio"]


def test_scoring_server_reads_its_keys_and_ignores_others(default_model: RewardModel) -> None:
    from evta.serve.server import Scorer, ServeConfig, encode_array

    scorer = Scorer(default_model, ServeConfig())
    assert scorer.info()["obs_set"] == "cameras+proprio" and sorted(scorer.spec) == default_model.observation_keys
    ep = metaworld_like(5)
    payload = {"task": ep.task, "observations": {k: encode_array(v) for k, v in ep.observations.items()}}
    payload["observations"]["depth"] = {"dtype": "bogus"}  # an extra key, even a malformed one, is not read
    job = scorer.parse(payload)
    assert sorted(job.observations) == ["corner", "gripperPOV", "proprio"]
    np.testing.assert_allclose(scorer.score([job])[0], default_model.predict(ep), atol=1e-5)


def test_online_wrapper_and_rlinf_read_the_model_keys(default_model: RewardModel) -> None:
    from evta.integrations.rlinf import EvtaRewardModel
    from evta.rl.wrapper import OnlineScorer

    ep = metaworld_like(6)
    scorer = OnlineScorer(default_model, 1, ep.task)
    online = [float(scorer.observe({k: v[t:t + 1] for k, v in ep.observations.items()}, [t == 0])[0])
              for t in range(ep.num_frames)]
    np.testing.assert_allclose(online, default_model.predict(ep), atol=1e-5)
    with pytest.raises(ValueError, match=r"no key 'proprio'.*obs_set 'cameras\+proprio'"):
        scorer.observe({k: ep.observations[k][:1] for k in CAMERAS}, [True])

    # RLinf: main/wrist cameras plus the robot's state ("states") mapped to proprio by default
    spec = {"main": METAWORLD_SPEC["corner"], "wrist": METAWORLD_SPEC["gripperPOV"], "proprio": METAWORLD_SPEC["proprio"]}
    model = RewardModel(ModelConfig(obs_spec=spec, obs_set="cameras+proprio", text_encoder="hash", d_model=16,
                                    n_layers=1, conv_channels=(8, 8))).eval()
    adapter = EvtaRewardModel({"device": "cpu", "per_frame_history": True}, model=model)
    assert adapter.key_map == {"main_images": "main", "wrist_images": "wrist", "states": "proprio"}
    obs = {"main_images": torch.from_numpy(ep.observations["corner"][:2]),
           "wrist_images": torch.from_numpy(ep.observations["gripperPOV"][:2]),
           "states": torch.from_numpy(ep.observations["proprio"][:2]),
           "extra_images": torch.zeros(2, 8, 8, 3, dtype=torch.uint8), "task_descriptions": [ep.task] * 2}
    rewards = adapter.compute_reward(obs)
    single = Episode(task=ep.task, success=False, observations={"main": ep.observations["corner"][:1],
                                                                "wrist": ep.observations["gripperPOV"][:1],
                                                                "proprio": ep.observations["proprio"][:1]})
    np.testing.assert_allclose(rewards.numpy()[0], model.predict(single)[0] - 1.0, atol=1e-5)


def test_the_vlm_backbone_records_the_cameras_set() -> None:
    from evta.models.qwen3vl import Qwen3VLRewardConfig

    cfg = Qwen3VLRewardConfig()
    assert cfg.obs_set == "cameras" and cfg.protocol()["obs_set"] == "cameras" and cfg.to_dict()["obs_set"] == "cameras"
    with pytest.raises(ValueError, match="reads camera images only"):
        Qwen3VLRewardConfig(obs_set="cameras+proprio")


def test_train_cli_offers_the_sets() -> None:
    from evta.cli import build_parser

    args = build_parser(only="train").parse_args(["train", "--store", "s", "--out", "o", "--obs-set", "cameras"])
    assert args.obs_set == "cameras" and TrainConfig().obs_set == DEFAULT_OBS_SET


def test_train_config_refuses_an_unknown_set_before_reading_data() -> None:
    with pytest.raises(ValueError, match=r"TrainConfig\.obs_set: unknown observation set 'images' \('images' is now "
                                         r"'cameras'\).*'cameras\+proprio', 'cameras', 'privileged'"):
        TrainConfig(obs_set="images")
    with pytest.raises(ValueError, match=r"TrainConfig\.obs_set: unknown observation set 'pixels'"):
        tiny_cfg(obs_set="pixels")


def test_a_model_passed_in_must_read_the_configs_set(default_model: RewardModel, tmp_path: Path) -> None:
    episodes = [metaworld_like(i) for i in range(2)]
    for obs_set in ("cameras", "privileged"):
        with pytest.raises(ValueError, match=rf"train: the model passed in reads obs_set 'cameras\+proprio' but the "
                                             rf"config asks obs_set '{obs_set}'.*--obs-set cameras\+proprio"):
            train(episodes, tiny_cfg(obs_set=obs_set), model=default_model)
    from evta.training.distributed import AccelerateConfig, train_accelerate

    with pytest.raises(ValueError, match=r"train: the model passed in reads obs_set 'cameras\+proprio'"):
        train_accelerate(episodes, tiny_cfg(obs_set="cameras"), model=default_model, acc=AccelerateConfig(cpu=True))


def test_train_cli_refuses_an_init_model_of_another_set(default_model: RewardModel, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    from evta.cli import main

    store = EpisodeStore(tmp_path / "store")
    for i in range(2):
        store.append(metaworld_like(i), source="test", seed=i)
    default_model.save_pretrained(tmp_path / "init")
    common = ["--store", str(tmp_path / "store"), "--out", str(tmp_path / "out"), "--init", str(tmp_path / "init"),
              "--epochs", "1", "--text-encoder", "hash", "--no-progress-bar"]
    assert main(["train", *common, "--obs-set", "privileged"]) == 1
    err = capsys.readouterr().err
    assert "reads obs_set 'cameras+proprio' but the config asks obs_set 'privileged'" in err
    assert not (tmp_path / "out" / "model").exists()
    assert main(["train", *common, "--max-steps", "1"]) == 0  # the default set: the model's own
