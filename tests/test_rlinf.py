"""The RLinf reward model against RLinf's interface, with reward inputs in the shapes its worker sends, and
against RLinf's own classes (``pip install 'evta[rlinf]'``; see ``real_rlinf``): its ``BaseRewardModel``,
its ``reward_model_registry`` / ``get_reward_model_class`` and the ``HistoryManager`` of its env worker,
driven with action chunks of 1, 4 and 10 env steps, p̂ checked against ``model.predict`` on the same
env-step window."""

from __future__ import annotations

import collections
import importlib
import importlib.util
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
    cfg.pop("per_frame_history", None)  # each test says how its history is kept
    cfg["steps_per_history_entry"] = 1  # these inputs hold one entry per env step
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
    now = {"main_images": torch.from_numpy(np.stack([main[-1], main[0]])),  # the call's own observations
           "wrist_images": torch.from_numpy(np.stack([wrist[-1], wrist[0]]))}
    inputs = {"history_input": {"history_window": {"main_images": [chw, []],
                                                   "wrist_images": [[torch.from_numpy(f) for f in wrist], []]}},
              "task_descriptions": ["push", "push"], **now}
    r = rm.compute_reward(inputs)
    assert r[0].item() == pytest.approx(expected_p(model, "push", main, wrist) - 1.0, abs=1e-4)
    # env 1 got no history (min_history_size, or off its interval): p̂ on the frames the call brought, never 0
    assert r[1].item() == pytest.approx(expected_p(model, "push", main[:1], wrist[:1]) - 1.0, abs=1e-5)
    assert rm.last_reward_source == ["history", "own record"]
    fresh = rlinf.EvtaRewardModel(example_cfg(path))
    with pytest.raises(ValueError, match=r"env 1: no history and no current observation: the checkpoint reads "
                                         r"'main' from RLinf's 'main_images'.*env sent \['history_input'"):
        fresh.compute_reward({k: v for k, v in inputs.items() if k not in now})
    with pytest.raises(ValueError, match=r"task_descriptions'\]\[1\]: empty"):
        fresh.compute_reward({**inputs, "task_descriptions": ["push", ""]})


def test_task_map_gives_the_model_the_instruction_it_was_trained_with(checkpoint):
    path, model = checkpoint
    rng = np.random.default_rng(4)
    main, wrist = [frames(rng, 9)] * 2, [frames(rng, 9)] * 2
    inputs = {"history_input": history_input(main, wrist), "task_descriptions": ["Push the puck to a goal", "push"]}
    mapped = rlinf.EvtaRewardModel({**example_cfg(path), "task_map": {"Push the puck to a goal": "push the puck"}})
    r = mapped.compute_reward(inputs)
    assert r[0].item() == pytest.approx(expected_p(model, "push the puck", main[0], wrist[0]) - 1.0, abs=1e-5)
    assert r[1].item() == pytest.approx(expected_p(model, "push", main[1], wrist[1]) - 1.0, abs=1e-5)  # as sent
    plain = rlinf.EvtaRewardModel(example_cfg(path)).compute_reward(inputs)
    assert plain[0].item() != pytest.approx(r[0].item(), abs=1e-4)  # the text does reach the model


def test_success_read_from_the_cumulative_flag(checkpoint):
    """RLinf passes a chunk's last sub-step infos: ``success`` there is False when the env succeeded earlier
    in the chunk, ``episode.success_once`` (or ``final_info.episode.success_once`` after a reset) is True."""
    path, _ = checkpoint
    rm = rlinf.EvtaRewardModel(example_cfg(path))
    rng = np.random.default_rng(3)
    main, wrist = [frames(rng, 9)] * 3, [frames(rng, 9)] * 3
    inputs = {"history_input": history_input(main, wrist), "task_descriptions": ["push"] * 3,
              "env_infos": {"success": torch.tensor([False, False, False]),
                            "episode": {"success_once": torch.tensor([True, False, False])},
                            "final_info": {"episode": {"success_once": torch.tensor([False, False, True])}}}}
    r = rm.compute_reward(inputs)
    assert r[0].item() == 0.0 and r[2].item() == 0.0 and r[1].item() < 0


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
    with pytest.raises(ValueError, match=r"history_buffers\.history_window\.history_size: 4 entries"):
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


# ---------------------------------------------------------------------------------------------- RLinf itself
def _package(monkeypatch, name: str, path: Path) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__path__ = [str(path)]
    monkeypatch.setitem(sys.modules, name, module)
    return module


def _light_reward_package(monkeypatch, root: Path) -> types.ModuleType:
    """RLinf's real ``rlinf/models/embodiment/reward/__init__.py`` and ``base_reward_model.py`` in an install
    without RLinf's heavy dependencies: ``rlinf.models``' own ``__init__`` (it needs Ray) is skipped, and the
    ResNet / VLM reward models (torchvision, transformers) are stand-ins under their RLinf names."""
    _package(monkeypatch, "rlinf.models", root / "models")
    _package(monkeypatch, "rlinf.models.embodiment", root / "models" / "embodiment")
    for module, classes in (("resnet_reward_model", ["ResNetRewardModel"]),
                            ("vlm_reward_model", ["VLMRewardModel", "HistoryVLMRewardModel"])):
        stand_in = types.ModuleType(f"rlinf.models.embodiment.reward.{module}")
        for cls in classes:
            setattr(stand_in, cls, type(cls, (), {}))
        monkeypatch.setitem(sys.modules, stand_in.__name__, stand_in)
    name = "rlinf.models.embodiment.reward"
    folder = root / "models" / "embodiment" / "reward"
    spec = importlib.util.spec_from_file_location(name, folder / "__init__.py",
                                                  submodule_search_locations=[str(folder)])
    package = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, package)
    spec.loader.exec_module(package)
    return package


@pytest.fixture(scope="module")
def real_rlinf():
    """RLinf's reward package and HistoryManager, and the plug-in re-imported on RLinf's BaseRewardModel."""
    pytest.importorskip("omegaconf")
    rlinf_pkg = pytest.importorskip("rlinf", reason="RLinf is not installed (pip install 'evta[rlinf]')")
    history = importlib.import_module("rlinf.workers.env.history_manager")
    before = set(sys.modules)
    with pytest.MonkeyPatch.context() as monkeypatch:
        try:
            reward = importlib.import_module("rlinf.models.embodiment.reward")
        except ImportError:  # RLinf installed without Ray / torchvision / transformers
            reward = _light_reward_package(monkeypatch, Path(rlinf_pkg.__file__).parent)
        importlib.reload(rlinf)
        try:
            yield types.SimpleNamespace(reward=reward, HistoryManager=history.HistoryManager)
        finally:
            for name in set(sys.modules) - before:
                if name.startswith("rlinf.models"):
                    del sys.modules[name]
    importlib.reload(rlinf)  # back on whatever base this environment gives


def make_checkpoint(tmp_path_factory, window, stride, name):
    torch.manual_seed(1)
    model = reward_model.RewardModel(reward_model.ModelConfig(
        obs_spec=SPEC, window=window, stride=stride, text_encoder="hash", d_model=32, n_layers=1, n_heads=2,
        conv_channels=(8, 16))).eval()
    path = tmp_path_factory.mktemp("ckpt") / name
    model.save_pretrained(path)
    return path, model


@pytest.fixture(scope="module")
def long_stride_checkpoint(tmp_path_factory):
    """w=3, s=20 env steps: a stride that one-entry-per-chunk histories of 1, 4 and 10 steps all hold."""
    return make_checkpoint(tmp_path_factory, 3, 20, "w3s20")


def rlinf_config(path, chunk, history_size, **model_keys):
    """The reward model's section of a whole RLinf config, as EmbodiedRewardWorker hands it over."""
    from omegaconf import OmegaConf, open_dict

    reward = yaml.safe_load(EXAMPLE.read_text())["reward"]
    reward["model"].pop("per_frame_history", None)  # each test says how its history is kept
    reward["model"].update(model_path=str(path), device="cpu", **model_keys)
    reward["model"]["history_buffers"]["history_window"]["history_size"] = history_size
    cfg = OmegaConf.create({"actor": {"model": {"num_action_chunks": chunk}}, "reward": reward})
    model_cfg = cfg.reward.model
    with open_dict(model_cfg):
        model_cfg.num_envs = 2
    return cfg, model_cfg


def test_plugin_subclasses_rlinfs_base_and_builds_through_its_registry(real_rlinf, checkpoint):
    base = real_rlinf.reward.BaseRewardModel
    assert base.__module__ == "rlinf.models.embodiment.reward.base_reward_model"
    assert issubclass(rlinf.EvtaRewardModel, base)
    assert rlinf.register_with_rlinf() is rlinf.EvtaRewardModel
    registry = real_rlinf.reward.reward_model_registry
    try:
        assert registry["evta"] is rlinf.EvtaRewardModel  # the class itself: RLinf calls reward_cls(cfg)
        path, _ = checkpoint
        _, model_cfg = rlinf_config(path, chunk=1, history_size=9)
        built = real_rlinf.reward.get_reward_model_class(model_cfg.model_type)(model_cfg)
        assert isinstance(built, base) and built.steps_per_entry == 1
        assert rlinf.register_with_rlinf() is rlinf.EvtaRewardModel  # again: a no-op
        registry["taken"] = object
        with pytest.raises(ValueError, match="already maps 'taken'"):
            rlinf.register_with_rlinf("taken")
    finally:
        registry.pop("evta", None), registry.pop("taken", None)


def test_register_with_a_read_only_registry(real_rlinf, monkeypatch):
    reward = real_rlinf.reward
    builtin = dict(reward.reward_model_registry)
    monkeypatch.setattr(reward, "reward_model_registry", types.MappingProxyType(builtin))
    monkeypatch.setattr(reward, "get_reward_model_class", reward.get_reward_model_class)  # undone after
    rlinf.register_with_rlinf()
    rlinf.register_with_rlinf("evta_v2")
    assert "evta" not in reward.reward_model_registry
    assert reward.get_reward_model_class("evta") is rlinf.EvtaRewardModel
    assert reward.get_reward_model_class("evta_v2") is rlinf.EvtaRewardModel
    assert reward.get_reward_model_class("resnet") is builtin["resnet"]
    with pytest.raises(ValueError, match="Unsupported reward model type"):
        reward.get_reward_model_class("nope")


def _episodes(rng, steps):
    """Per env, its episodes' frames at env steps 1..L (RLinf never puts the reset observation in a history)."""
    return [[{"main": frames(rng, n), "wrist": frames(rng, n)} for n in lengths] for lengths in steps]


def _drive(rm, history, model, chunk, per_frame, seed):
    """Two envs through RLinf's HistoryManager as its env worker drives it, one call per action chunk; env 1's
    first episode ends mid-run (dones), so its history restarts. Per call: the model's own p̂ at that env step
    over the episode's env-step frames (``want``), the plug-in's p̂, its rewards and the rule that served each
    env. ``history=None``: per_step mode (no history_input)."""
    chunks = 60 // chunk
    half = chunks // 2 * chunk
    episodes = _episodes(np.random.default_rng(seed), [[chunks * chunk], [half, chunks * chunk - half]])
    tasks = ["put the bowl on the plate", "open the drawer"]
    expected = [[model.predict(Episode(task=tasks[env], observations=ep, success=False)) for ep in eps]
                for env, eps in enumerate(episodes)]
    position = [[0, 0], [0, 0]]  # per env: (episode, env steps done in it)
    calls = []
    for _ in range(chunks):
        step_frames, dones, want, first = [], torch.zeros(2, dtype=torch.bool), np.zeros(2), np.zeros(2)
        for env in range(2):
            ep, t = position[env]
            step_frames.append([{k: v[t + i] for k, v in episodes[env][ep].items()} for i in range(chunk)])
            t += chunk
            want[env] = expected[env][ep][t - 1]
            one = {k: v[t - 1:t] for k, v in episodes[env][ep].items()}  # the newest frame alone, padded
            first[env] = model.predict(Episode(task=tasks[env], observations=one, success=False))[0]
            if t == len(episodes[env][ep]["main"]):
                dones[env] = True
                ep, t = ep + 1, 0
            position[env] = [ep, t]

        def batched(i, step_frames=step_frames):
            return {f"{k}_images": torch.from_numpy(np.stack([step_frames[e][i][k] for e in range(2)]))
                    for k in ("main", "wrist")}
        if per_frame:  # the overlay's env worker appends every frame of the chunk
            for i in range(chunk):
                history.append_to_history_entries(batched(i))
        elif history is not None:
            history.append_to_history_entries(batched(chunk - 1))  # stock: the chunk's last frame
        reward_input = {**batched(chunk - 1), "task_descriptions": tasks, "dones": dones}
        if history is not None:
            reward_input["history_input"], _ = history.build_history_input(dones=dones)
        rewards = rm.compute_reward(reward_input)
        calls.append(types.SimpleNamespace(want=want, first=first, p=rm.last_success_probability.copy(),
                                           rewards=rewards.numpy().copy(), source=list(rm.last_reward_source),
                                           dones=dones.numpy().copy()))
    assert position == [[1, 0], [2, 0]]
    return calls


@pytest.mark.parametrize("mode,chunk,ckpt", [
    ("chunk", 1, "w5s2"), ("chunk", 4, "w3s20"), ("chunk", 10, "w3s20"),   # stock RLinf: one entry per chunk
    ("frame", 1, "w5s2"), ("frame", 4, "w5s2"), ("frame", 10, "w5s2"),     # the overlay: every frame kept
    ("per_step", 4, "w3s20"),                                              # no history_input: our own buffer
])
def test_p_equals_predict_on_the_env_step_window(real_rlinf, checkpoint, long_stride_checkpoint, mode, chunk,
                                                 ckpt):
    """History size exactly a window's span, input_interval 1: p̂ of every call is the model's own prediction
    at that env step."""
    path, model = checkpoint if ckpt == "w5s2" else long_stride_checkpoint
    per_frame = mode == "frame"
    entries = (model.window - 1) * (model.stride // (1 if per_frame else chunk)) + 1
    cfg, model_cfg = rlinf_config(path, chunk, history_size=entries,
                                  **({"per_frame_history": True} if per_frame else {}))
    if mode == "per_step":
        from omegaconf import open_dict

        with open_dict(model_cfg):
            del model_cfg["history_buffers"], model_cfg["history_buffer_name"]
    rm = rlinf.EvtaRewardModel(model_cfg)
    assert rm.steps_per_entry == (1 if per_frame else chunk)
    history = None if mode == "per_step" else real_rlinf.HistoryManager(cfg.reward, num_envs=2)
    calls = _drive(rm, history, model, chunk, per_frame, seed=chunk)
    for call in calls:
        np.testing.assert_allclose(call.p, call.want, atol=2e-5)
        np.testing.assert_allclose(call.rewards, call.want - 1.0, atol=2e-5)
    assert {s for call in calls for s in call.source} == {"own record" if mode == "per_step" else "history"}


# RLinf's history configurations: input_interval 1, unset (RLinf then uses history_size), 3 without
# input_on_done, 3 with it, and a min_history_size; every buffer longer than the window, so a window read from
# the oldest entries instead of the newest is wrong.
HISTORY_CONFIGS = {
    "interval 1": {"input_interval": 1, "input_on_done": True},
    "interval unset": {"input_interval": None, "input_on_done": None},
    "interval 3": {"input_interval": 3, "input_on_done": False},
    "interval 3, on done": {"input_interval": 3, "input_on_done": True},
    "min_history_size 6": {"input_interval": 1, "min_history_size": 6},
}


@pytest.mark.parametrize("config", sorted(HISTORY_CONFIGS))
@pytest.mark.parametrize("chunk,ckpt", [(1, "w5s2"), (4, "w3s20")])
def test_every_rlinf_history_config_on_a_stock_history(real_rlinf, checkpoint, long_stride_checkpoint, config,
                                                       chunk, ckpt):
    """Stock RLinf (one entry per chunk), a buffer 3 entries longer than the window: no exception, and every
    call's p̂ is the model's prediction at that env step, whether RLinf sent the window (on its interval) or
    the plug-in served it from its own record of the calls (off the interval, below min_history_size, the
    partial history sent at done). So the return equals that of input_interval 1, step for step."""
    from omegaconf import open_dict

    path, model = checkpoint if ckpt == "w5s2" else long_stride_checkpoint
    entries = (model.window - 1) * (model.stride // chunk) + 1
    cfg, model_cfg = rlinf_config(path, chunk, history_size=entries + 3)
    with open_dict(model_cfg):
        buffer = model_cfg.history_buffers.history_window
        for key, value in HISTORY_CONFIGS[config].items():
            if value is None:
                del buffer[key]
            else:
                buffer[key] = value
    rm = rlinf.EvtaRewardModel(model_cfg)
    calls = _drive(rm, real_rlinf.HistoryManager(cfg.reward, num_envs=2), model, chunk, False, seed=7)
    for call in calls:
        np.testing.assert_allclose(call.p, call.want, atol=2e-5)
        np.testing.assert_allclose(call.rewards, call.want - 1.0, atol=2e-5)
        assert (call.rewards < 0).all()  # no success here, so 0 would be a reward claimed for lack of data
    sources = {s for call in calls for s in call.source}
    assert sources == ({"history"} if config == "interval 1" else {"history", "own record"})


def test_a_per_frame_history_off_its_interval_holds_the_last_window(real_rlinf, checkpoint):
    """Per-frame history (w=5, s=2) with 4-step chunks and RLinf's default interval (history_size = 9 calls):
    calls 4 env steps apart cannot serve a stride of 2, so off the interval an env keeps the p̂ of the last
    window scored in its episode, and before the first one it is scored on its newest frame alone."""
    path, model = checkpoint
    cfg, model_cfg = rlinf_config(path, 4, history_size=9, per_frame_history=True)
    from omegaconf import open_dict

    with open_dict(model_cfg):
        del model_cfg.history_buffers.history_window["input_interval"]
        model_cfg.history_buffers.history_window.input_on_done = False
    rm = rlinf.EvtaRewardModel(model_cfg)
    assert rm.own_stride is None
    calls = _drive(rm, real_rlinf.HistoryManager(cfg.reward, num_envs=2), model, 4, True, seed=5)
    held = [None, None]
    for call in calls:
        assert (call.rewards < 0).all()
        for env in range(2):
            source = call.source[env]
            if source == "history":
                assert call.p[env] == pytest.approx(call.want[env], abs=2e-5)
            elif source == "newest frame":
                assert held[env] is None and call.p[env] == pytest.approx(call.first[env], abs=2e-5)
            else:
                assert source == "held" and call.p[env] == held[env]
            held[env] = None if call.dones[env] else call.p[env]
    counts = collections.Counter(s for call in calls for s in call.source)
    # RLinf counts entries (4 a call) against an interval of 9: env 0 is sent a window once, at its 36th frame
    assert counts == {"history": 1, "held": 26, "newest frame": 3}


def test_strides_a_chunk_history_cannot_hold_are_refused(real_rlinf, checkpoint):
    """The issue's case: w=5, s=2 on stock RLinf with 4- and 10-step chunks would read a window over 8 / 20
    chunks (32 / 80 env steps): refused, naming the keys and the way out."""
    path, _ = checkpoint
    for chunk in (4, 10):
        _, model_cfg = rlinf_config(path, chunk, history_size=9)
        with pytest.raises(ValueError, match=rf"actor\.model\.num_action_chunks: {chunk} env steps between "
                                             r"history entries.*per_frame_history: true"):
            rlinf.EvtaRewardModel(model_cfg)
    _, model_cfg = rlinf_config(path, 10, history_size=9, steps_per_history_entry=4)
    with pytest.raises(ValueError, match=r"reward\.model\.steps_per_history_entry: 4 env steps"):
        rlinf.EvtaRewardModel(model_cfg)
    _, model_cfg = rlinf_config(path, 10, history_size=9, steps_per_history_entry=2)
    assert rlinf.EvtaRewardModel(model_cfg).entry_stride == 1  # the explicit key wins over the chunk length
    _, model_cfg = rlinf_config(path, 10, history_size=8, per_frame_history=True)
    with pytest.raises(ValueError, match=r"history_size: 8 entries, but a window \(w=5, s=2 env steps\) "
                                         r"spans 9 entries"):
        rlinf.EvtaRewardModel(model_cfg)
    _, model_cfg = rlinf_config(path, 10, history_size=9, per_frame_history=True, steps_per_history_entry=10)
    with pytest.raises(ValueError, match="contradicts reward.model.per_frame_history"):
        rlinf.EvtaRewardModel(model_cfg)
    with pytest.raises(ValueError, match=r"steps_per_history_entry: not set.*actor\.model\.num_action_chunks"):
        rlinf.EvtaRewardModel({k: v for k, v in example_cfg(path).items() if k != "steps_per_history_entry"})
    cfg = {**example_cfg(path), "history_buffers": {"history_window": {
        "history_size": 9, "input_interval": 2, "input_on_done": True, "history_keys": ["main_images",
                                                                                        "wrist_images"]}}}
    assert rlinf.EvtaRewardModel(cfg).own_stride == 2  # a stock history: done-time partials come from the record
    _, model_cfg = rlinf_config(path, 4, history_size=9, per_frame_history=True)
    from omegaconf import open_dict

    with open_dict(model_cfg):
        model_cfg.history_buffers.history_window.update(input_interval=2, input_on_done=True)
    with pytest.raises(ValueError, match=r"input_on_done: with input_interval 2 and a per-frame history.*calls 4 "
                                         r"env steps apart cannot serve a stride of 2"):
        rlinf.EvtaRewardModel(model_cfg)
    cfg, model_cfg = rlinf_config(path, 1, history_size=9)
    cfg.reward.history_reward_assign = True
    with pytest.raises(ValueError, match=r"reward\.history_reward_assign: true adds each scored reward"):
        rlinf.EvtaRewardModel(model_cfg)


def test_the_shipped_example_builds_for_a_w5_s2_checkpoint(checkpoint):
    path, _ = checkpoint
    cfg = yaml.safe_load(EXAMPLE.read_text())["reward"]["model"]
    cfg.update(model_path=str(path), device="cpu", num_envs=2)
    rm = rlinf.EvtaRewardModel(cfg)
    assert rm.steps_per_entry == 1  # per-frame history: entries are env steps
