"""The RLinf reward model against RLinf's interface, with reward inputs in the shapes its worker sends."""

from __future__ import annotations

import inspect
import sys
import types
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
reward_model = pytest.importorskip("evta.models.reward_model")
yaml = pytest.importorskip("yaml")

from evta import Episode  # noqa: E402
from evta.integrations import rlinf  # noqa: E402

SPEC = {"main": {"kind": "image", "shape": [16, 16, 3]}, "wrist": {"kind": "image", "shape": [16, 16, 3]}}
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "rlinf" / "evta_reward.yaml"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = reward_model.RewardModel(reward_model.ModelConfig(
        obs_spec=SPEC, window=5, stride=2, text_encoder="hash", d_model=32, n_layers=1, n_heads=2,
        conv_channels=(8, 16))).eval()
    path = tmp_path_factory.mktemp("ckpt") / "model"
    model.save_pretrained(path)
    return path, model


def example_cfg(path):
    cfg = yaml.safe_load(EXAMPLE.read_text())["reward"]["model"]
    cfg.update(model_path=str(path), device="cpu", num_envs=3)  # RLinf's worker injects num_envs
    return cfg


def frames(rng, n):
    return rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)


def history_input(main, wrist):
    """history_input[buffer][key][env] = list of frames, as RLinf's history buffers deliver them."""
    return {"history_window": {"main_images": [[torch.from_numpy(f) for f in m] for m in main],
                               "wrist_images": [[torch.from_numpy(f) for f in w] for w in wrist]}}


def expected_p(model, task, main, wrist):
    ep = Episode(task=task, observations={"main": main, "wrist": wrist}, success=False)
    return float(model.predict(ep, anchors=np.array([len(main) - 1]))[0])


def test_interface_matches_rlinf_base():
    sig = inspect.signature(rlinf.EvtaRewardModel.compute_reward)
    assert list(sig.parameters)[1:] == ["observations", "task_descriptions"]  # BaseRewardModel's names
    assert list(inspect.signature(rlinf.EvtaRewardModel.forward).parameters)[1:] == ["input_data", "labels"]
    assert list(inspect.signature(rlinf.EvtaRewardModel.__init__).parameters)[1] == "cfg"
    assert issubclass(rlinf.EvtaRewardModel, torch.nn.Module)


def test_history_buffer_rewards_and_success_anchoring(checkpoint):
    path, model = checkpoint
    rm = rlinf.EvtaRewardModel(example_cfg(path))
    rm = rm.to("cpu").eval()  # what EmbodiedRewardWorker does
    rng = np.random.default_rng(0)
    main = [frames(rng, 9), frames(rng, 3), frames(rng, 9)]
    wrist = [frames(rng, 9), frames(rng, 3), frames(rng, 9)]
    tasks = ["put the bowl on the plate", "open the drawer", "put the bowl on the plate"]
    inputs = {"history_input": history_input(main, wrist), "task_descriptions": tasks,
              "dones": torch.zeros(3, dtype=torch.bool),
              "env_infos": {"success": torch.tensor([False, False, True])}}
    r = rm.compute_reward(inputs)
    assert r.shape == (3,) and r.dtype == torch.float32
    for env in (0, 1):
        assert r[env].item() == pytest.approx(expected_p(model, tasks[env], main[env], wrist[env]) - 1.0, abs=1e-5)
    assert r[2].item() == 0.0  # first success: the outcome, 0 under p - 1
    # next step: env 2 stays at 0 after its success; chunked dones [B, chunks] end env 2's episode
    inputs["env_infos"] = {"success": torch.tensor([[False, False], [False, False], [False, False]])}
    inputs["dones"] = torch.tensor([[False, False], [False, False], [False, True]])
    r = rm.compute_reward(inputs)
    assert r[2].item() == 0.0 and r[0].item() < 0
    # after dones the env is a new episode: p - 1 again
    inputs["dones"] = torch.zeros(3, dtype=torch.bool)
    r = rm.compute_reward(inputs)
    assert r[2].item() == pytest.approx(expected_p(model, tasks[2], main[2], wrist[2]) - 1.0, abs=1e-5)
    # success nested under final_info/episode, RLinf's other place for it
    r = rm.compute_reward({**inputs, "env_infos": {"final_info": {"episode": {"success_once": [1, 0, 0]}}}})
    assert r[0].item() == 0.0 and r[1].item() < 0


def test_empty_history_and_float_chw_frames(checkpoint):
    path, model = checkpoint
    rm = rlinf.EvtaRewardModel(example_cfg(path))
    rng = np.random.default_rng(1)
    main, wrist = frames(rng, 5), frames(rng, 5)
    chw = [torch.from_numpy(f).permute(2, 0, 1).float() / 255.0 for f in main]  # [C, H, W] in [0, 1]
    inputs = {"history_input": {"history_window": {"main_images": [chw, []],
                                                   "wrist_images": [[torch.from_numpy(f) for f in wrist], []]}},
              "task_descriptions": ["push", "push"]}
    r = rm.compute_reward(inputs)
    assert r[1].item() == 0.0  # no frames yet: no reward
    assert r[0].item() == pytest.approx(expected_p(model, "push", main, wrist) - 1.0, abs=1e-4)


def test_own_history_without_history_input(checkpoint):
    path, model = checkpoint
    cfg = example_cfg(path)
    del cfg["history_buffers"], cfg["history_buffer_name"]
    rm = rlinf.EvtaRewardModel(cfg)
    rng = np.random.default_rng(2)
    main, wrist = frames(rng, 12), frames(rng, 12)
    for t in range(12):
        r = rm.compute_reward({"main_images": torch.from_numpy(main[t:t + 1]),
                               "wrist_images": torch.from_numpy(wrist[t:t + 1]), "task_descriptions": ["push"]})
    lo = 12 - 9  # the buffer keeps (w-1)s+1 = 9 frames: the window ending at the newest one
    assert r[0].item() == pytest.approx(expected_p(model, "push", main[lo:], wrist[lo:]) - 1.0, abs=1e-5)


def test_config_errors_name_the_key(checkpoint):
    path, _ = checkpoint
    cfg = example_cfg(path)
    cfg["history_buffers"]["history_window"]["history_size"] = 4
    with pytest.raises(ValueError, match=r"history_buffers\.history_window\.history_size: 4 frames"):
        rlinf.EvtaRewardModel(cfg)
    cfg = example_cfg(path)
    cfg["history_buffers"]["history_window"]["history_keys"] = ["main_images"]
    with pytest.raises(ValueError, match=r"history_keys: add \['wrist_images'\]"):
        rlinf.EvtaRewardModel(cfg)
    with pytest.raises(ValueError, match="model_path"):
        rlinf.EvtaRewardModel({"model_type": "evta"})
    rm = rlinf.EvtaRewardModel(example_cfg(path))
    big = np.zeros((9, 32, 32, 3), np.uint8)
    bad = {"history_input": history_input([big], [big]), "task_descriptions": ["push"]}
    with pytest.raises(ValueError, match=r"env 0: 'main_images': frames of shape \[32, 32, 3\]"):
        rm.compute_reward(bad)
    resized = rlinf.EvtaRewardModel({**example_cfg(path), "resize_images": True}).compute_reward(bad)
    assert resized.shape == (1,) and resized[0].item() < 0
    with pytest.raises(NotImplementedError, match="evta train"):
        rm(torch.zeros(1))


@pytest.mark.parametrize("lazy", [True, False])
def test_register_with_rlinf_registry_shapes(monkeypatch, lazy):
    # Stand-ins for rlinf.models.embodiment.reward's registry, in both of its released shapes.
    registry = {"resnet": ("rlinf.models.embodiment.reward.resnet_reward_model", "ResNetRewardModel")} if lazy \
        else {"resnet": object}
    package = types.ModuleType("rlinf.models.embodiment.reward")
    package.reward_model_registry = registry
    for name in ("rlinf", "rlinf.models", "rlinf.models.embodiment"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setitem(sys.modules, "rlinf.models.embodiment.reward", package)
    sys.modules["rlinf.models.embodiment"].reward = package
    sys.modules["rlinf.models"].embodiment = sys.modules["rlinf.models.embodiment"]
    sys.modules["rlinf"].models = sys.modules["rlinf.models"]
    rlinf.register_with_rlinf()
    assert registry["evta"] == (("evta.integrations.rlinf", "EvtaRewardModel") if lazy else rlinf.EvtaRewardModel)
