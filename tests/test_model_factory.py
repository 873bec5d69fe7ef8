"""One model loader: ``load_model`` recognises both backbones' directories, and every command that takes a
model directory (eval, score, relabel, serve) runs on a tiny Qwen3-VL checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from evta import Episode, EpisodeStore  # noqa: E402
from evta.cli import main as cli_main  # noqa: E402
from evta.models import factory  # noqa: E402
from evta.models.base import CheckpointError  # noqa: E402
from evta.models.factory import checkpoint_kind, load_model, observation_spec  # noqa: E402
from evta.models.reward_model import ModelConfig, RewardModel  # noqa: E402

CAMERAS = ("corner", "gripperPOV")
SIZE = 32  # stored images; the VLM resizes them to its 64 x 64


def episode(seed: int, frames: int = 6, success: bool = True) -> Episode:
    rng = np.random.default_rng(seed)
    obs = {k: rng.integers(0, 256, (frames, SIZE, SIZE, 3), dtype=np.uint8) for k in CAMERAS}
    return Episode(task="open the drawer" if seed % 2 else "push the puck", observations=obs, success=success,
                   name=f"ep{seed}")


def small_model() -> RewardModel:
    torch.manual_seed(0)
    spec = {k: {"kind": "image", "shape": [SIZE, SIZE, 3]} for k in CAMERAS}
    return RewardModel(ModelConfig(obs_spec=spec, window=5, stride=2, text_encoder="hash", d_model=32, n_layers=1,
                                   n_heads=2, conv_channels=(8, 16))).eval()


@pytest.fixture(scope="module")
def vlm_dir(tmp_path_factory):
    """A tiny random Qwen3-VL reward model saved to a directory, and the model itself."""
    pytest.importorskip("transformers")
    pytest.importorskip("peft")
    from evta.models.qwen3vl import Qwen3VLRewardConfig, Qwen3VLRewardModel
    from evta.models.tiny_qwen import build_tiny_qwen3vl

    torch.set_num_threads(1)
    base = build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny-qwen3vl"), seed=0)
    torch.manual_seed(0)
    model = Qwen3VLRewardModel(Qwen3VLRewardConfig(base_model=str(base), local_files_only=True, cameras=CAMERAS,
                                                   image_size=(64, 64))).eval()
    with torch.no_grad():  # a head far from zero, so that p differs visibly between windows
        model.head.weight.mul_(50.0)
    directory = tmp_path_factory.mktemp("vlm") / "model"
    model.save_pretrained(directory)
    return directory, model


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("stores")
    demos, rollouts = EpisodeStore(root / "demos"), EpisodeStore(root / "rollouts")
    demos.extend([episode(0), episode(1, frames=7)], source="test")
    rollouts.extend([episode(2, success=True), episode(3, success=False), episode(5, frames=4, success=False)],
                    source="test")
    return demos, rollouts


# ---------------------------------------------------------------------------------------------- the factory
def test_loads_the_small_backbone(tmp_path):
    model = small_model()
    model.save_pretrained(tmp_path / "small")
    loaded = load_model(tmp_path / "small", expect={"window": 5, "stride": 2, "obs_set": "cameras"})
    assert isinstance(loaded, RewardModel) and not loaded.training
    assert checkpoint_kind(tmp_path / "small") == "small"
    ep = episode(0)
    np.testing.assert_allclose(loaded.predict(ep), model.predict(ep), atol=1e-6)
    with pytest.raises(CheckpointError, match="protocol mismatch on 'stride'"):
        load_model(tmp_path / "small", expect={"stride": 3})
    with pytest.raises(TypeError, match=r"small-backbone checkpoint; \['base_model'\] are Qwen3-VL"):
        load_model(tmp_path / "small", base_model="elsewhere")
    assert load_model(tmp_path / "small", base_model=None) is not None  # unset options are dropped
    assert observation_spec(loaded) == {k: {"kind": "image", "shape": [SIZE, SIZE, 3]} for k in CAMERAS}


def test_one_loader_everywhere():
    import evta
    import evta.eval.evaluate
    import evta.models
    import evta.training.distributed

    assert evta.load_model is evta.models.load_model is evta.training.distributed.load_model is evta.eval.evaluate.load_model \
        is load_model
    assert evta.CheckpointError is CheckpointError
    # the factory names the files and formats the loaders write (it does not import them, to stay torch-free)
    from evta.models import qwen3vl, reward_model

    assert factory._KINDS == {"small": (reward_model.WEIGHTS_NAME, reward_model.CHECKPOINT_FORMAT),
                              "qwen3-vl": (qwen3vl.WEIGHTS_NAME, qwen3vl.CHECKPOINT_FORMAT)}


def test_refuses_what_is_not_a_model_directory(tmp_path):
    with pytest.raises(CheckpointError, match=r"nomodel/model\.safetensors: no such checkpoint file \(nor "
                                              r"adapter\.safetensors\): the model directory .*nomodel does not exist"):
        load_model(tmp_path / "nomodel")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"empty: not an evta model directory: it holds nothing .*"
                                              r"model\.safetensors \(the small backbone\) or adapter\.safetensors "
                                              r"\(Qwen3-VL \+ LoRA\)"):
        load_model(tmp_path / "empty")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("hello")
    (tmp_path / "other" / "config.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(CheckpointError, match=r"other: not an evta model directory: it holds config\.json, "
                                              r"notes\.txt, not model\.safetensors"):
        load_model(tmp_path / "other")
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match=r"file: not a model directory but a file"):
        load_model(tmp_path / "file")
    # a small-backbone directory whose weights file is gone: config.json names the kind, its loader the file
    small_model().save_pretrained(tmp_path / "half")
    (tmp_path / "half" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"half/model\.safetensors: no such checkpoint file"):
        load_model(tmp_path / "half")


def test_loads_the_vlm_and_refuses_its_base_model(vlm_dir):
    from evta.models.qwen3vl import Qwen3VLRewardModel

    directory, model = vlm_dir
    assert checkpoint_kind(directory) == "qwen3-vl"
    loaded = load_model(directory, expect={"window": 5, "stride": 2, "obs_set": "cameras"}, dtype="float32")
    assert isinstance(loaded, Qwen3VLRewardModel) and not loaded.training
    ep = episode(4)
    p = loaded.predict(ep)
    np.testing.assert_allclose(p, model.predict(ep), atol=1e-6)
    assert p.std() > 1e-4
    assert observation_spec(loaded) == {k: {"kind": "image", "shape": [None, None, 3]} for k in CAMERAS}
    with pytest.raises(CheckpointError, match="protocol mismatch on 'obs_set'"):
        load_model(directory, expect={"obs_set": "cameras+proprio"})
    # the base model's own directory (config.json + model.safetensors of Hugging Face) is not an evta checkpoint
    with pytest.raises(CheckpointError, match="without an evta header"):
        load_model(model.config.base_model)


# ---------------------------------------------------------------------------------------------- the commands
def test_eval_score_relabel_on_a_vlm_directory(vlm_dir, stores, tmp_path, capsys):
    from evta.rl.relabel import read_rewards

    directory, model = vlm_dir
    demos, rollouts = stores
    expected = [model.predict(ep) for ep in rollouts]

    assert cli_main(["eval", "--model", str(directory), "--demos", str(demos.root), "--rollouts",
                     str(rollouts.root), "--out", str(tmp_path / "eval"), "--every", "2"]) == 0
    results = json.loads((tmp_path / "eval" / "results.json").read_text())["model"]
    assert results["average"]["n_rollouts"] == 3 and results["average"]["n_demos"] == 2
    terminal = [row["p"] for rows in results["terminal"].values() for row in rows]
    assert sorted(terminal) == pytest.approx(sorted(float(p[-1]) for p in expected), abs=1e-5)

    assert cli_main(["score", "--model", str(directory), "--store", str(rollouts.root), "--out",
                     str(tmp_path / "p.jsonl"), "--no-progress"]) == 0
    lines = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    for line, p in zip(lines, expected, strict=True):
        np.testing.assert_allclose(line["p"], p, atol=1e-5)

    assert cli_main(["relabel", "--model", str(directory), "--store", str(rollouts.root), "--out",
                     str(tmp_path / "r.jsonl")]) == 0
    rows = list(read_rewards(tmp_path / "r.jsonl"))
    assert [r["id"] for r in rows] == [0, 1, 2]
    for row, p, ep in zip(rows, expected, rollouts):
        np.testing.assert_allclose(row["success_probability"], p, atol=1e-5)
        assert len(row["reward"]) == ep.num_frames - 1
    header = json.loads((tmp_path / "r.jsonl").read_text().splitlines()[0])
    assert header["protocol"]["observation_keys"] == list(CAMERAS)
    capsys.readouterr()

    assert cli_main(["score", "--model", str(tmp_path / "nomodel"), "--store", str(rollouts.root), "--out",
                     str(tmp_path / "q.jsonl")]) == 1
    assert "evta score: error: " in capsys.readouterr().err


def test_train_init_from_a_vlm_directory(vlm_dir, stores, tmp_path, capsys):
    from evta.models.qwen3vl import Qwen3VLRewardModel

    directory, model = vlm_dir
    _, rollouts = stores
    args = ["train", "--store", str(rollouts.root), "--out", str(tmp_path / "t"), "--init", str(directory),
            "--obs-set", "cameras", "--epochs", "2", "--batch-size", "4", "--chunk", "2", "--lr", "5e-3",
            "--no-progress-bar"]
    assert cli_main([*args, "--max-steps", "1"]) == 0  # a pause: the checkpoint is written, model/ is not
    from safetensors import safe_open

    with safe_open(str(tmp_path / "t" / "checkpoint.safetensors"), framework="pt") as fh:
        keys = list(fh.keys())  # noqa: SIM118 (safe_open is not iterable)
    # the checkpoint holds both adapters, [REWARD] embeddings and heads, never the frozen base model
    assert any(k.startswith("model.online.lora.") for k in keys) and any(k.startswith("model.target.") for k in keys)
    assert not any("embed_tokens" in k or "visual" in k for k in keys if k.startswith("model."))
    assert not (tmp_path / "t" / "model").exists() and "paused at step 1" in capsys.readouterr().out
    assert cli_main(args) == 0  # the same command without the pause resumes and finishes
    log = json.loads((tmp_path / "t" / "train_log.json").read_text())
    assert log["step"] > 1 and log["processes"] == 1
    trained = load_model(tmp_path / "t" / "model")
    assert isinstance(trained, Qwen3VLRewardModel)
    ep = episode(2)
    assert np.abs(trained.predict(ep) - model.predict(ep)).max() > 1e-5  # it took a step from the init weights


def test_serve_on_a_vlm_directory(vlm_dir, monkeypatch, capsys):
    from evta.cli import serve
    from evta.serve.client import RewardClient

    directory, model = vlm_dir
    ep = episode(6, frames=5)
    answers = {}

    def one_request(server):  # in place of serving forever: start in the background, ask once, return
        server.start()
        client = RewardClient(server.url, timeout=120)
        answers["info"] = client.info()
        answers["p"] = client.score(ep.task, ep.observations)
        answers["anchors"] = client.score(ep.task, ep.observations, anchors=[4])

    monkeypatch.setattr(serve.RewardServer, "serve_forever", one_request)
    parser = __import__("argparse").ArgumentParser()
    serve.add_arguments(parser)
    assert serve.run(parser.parse_args(["--model", str(directory), "--port", "0"])) == 0
    assert "evta serve: " in capsys.readouterr().err
    assert answers["info"]["model"] == "Qwen3VLRewardModel" and answers["info"]["obs_set"] == "cameras"
    assert answers["info"]["obs_spec"] == {k: {"kind": "image", "shape": [None, None, 3]} for k in CAMERAS}
    expected = model.predict(ep)
    np.testing.assert_allclose(answers["p"], expected, atol=1e-5)
    np.testing.assert_allclose(answers["anchors"], expected[[4]], atol=1e-5)


def test_rl_reward_spec_reads_either_backbone(vlm_dir, tmp_path):
    """``evta rl`` (and rler's online rewards): the cameras to render, their size, the episode rewards."""
    from evta.rl.reward import episode_rewards
    from evta.rl.run import RewardSpec

    directory, model = vlm_dir
    spec = RewardSpec("evta", max_steps=25, model_dir=str(directory), obs_set="cameras")
    assert (spec.cameras, spec.size, spec.obs_set) == (CAMERAS, 64, "cameras")  # rendered at the VLM's size
    ep = episode(9)
    np.testing.assert_allclose(spec.episode(ep), episode_rewards(model, ep)[1], atol=1e-6)
    small_model().save_pretrained(tmp_path / "small")
    small = RewardSpec("evta", max_steps=25, model_dir=str(tmp_path / "small"))
    assert (small.cameras, small.size, small.obs_set) == (CAMERAS, SIZE, "cameras")


def test_scorer_batches_vlm_requests_of_different_image_sizes(vlm_dir):
    from evta.serve.server import RequestError, Scorer, ServeConfig, encode_array

    _, model = vlm_dir
    scorer = Scorer(model, ServeConfig())
    small, large = episode(7, frames=4), episode(8, frames=3)
    large = Episode(task=large.task, observations={k: np.repeat(np.repeat(v, 2, 1), 2, 2)  # 64 x 64
                                                   for k, v in large.observations.items()}, success=False)
    jobs = [scorer.parse({"task": ep.task, "observations": {k: encode_array(v) for k, v in ep.observations.items()}})
            for ep in (small, large, small)]
    got = scorer.score(jobs)
    for p, ep in zip(got, (small, large, small), strict=True):
        np.testing.assert_allclose(p, model.predict(ep), atol=1e-5)
    flat = {k: encode_array(v[..., 0]) for k, v in small.observations.items()}  # [N, H, W]: not an image
    with pytest.raises(RequestError, match=r"shape \[4, 32, 32\] but the model reads \[N, any, any, 3\]"):
        scorer.parse({"task": "x", "observations": flat})


def test_the_rlinf_plugin_loads_a_vlm_checkpoint_and_scores_as_predict(vlm_dir):
    pytest.importorskip("omegaconf")
    from evta.integrations import rlinf

    directory, model = vlm_dir
    cfg = {"model_path": str(directory), "device": "cpu", "num_envs": 1, "per_frame_history": True,
           "obs_key_map": {"main_images": "corner", "wrist_images": "gripperPOV"},
           "history_buffer_name": "history_window",
           "history_buffers": {"history_window": {"history_size": 9, "input_interval": 1,
                                                  "history_keys": ["main_images", "wrist_images"]}}}
    rm = rlinf.EvtaRewardModel(cfg)
    ep = episode(7, frames=9, success=False)
    history = {"history_window": {"main_images": [[torch.from_numpy(f) for f in ep.observations["corner"]]],
                                  "wrist_images": [[torch.from_numpy(f) for f in ep.observations["gripperPOV"]]]}}
    reward = rm.compute_reward({"history_input": history, "task_descriptions": [ep.task]})
    expected = float(model.predict(ep, anchors=np.array([ep.num_frames - 1]))[0]) - 1.0
    assert float(reward[0]) == pytest.approx(expected, abs=1e-4)
