"""The Qwen3-VL backbone on a tiny randomly initialised Qwen3-VL built locally (no download)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("transformers")
pytest.importorskip("peft")
torch = pytest.importorskip("torch")

from evta.data.episode import Episode  # noqa: E402
from evta.data.windows import compact, window_indices  # noqa: E402
from evta.models.base import CheckpointError  # noqa: E402

pytestmark = pytest.mark.vlm
CAMERAS = ("corner", "gripperPOV")


@pytest.fixture(scope="module")
def tiny_base(tmp_path_factory):
    from evta.models.tiny_qwen import build_tiny_qwen3vl

    torch.set_num_threads(1)
    return build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny-qwen3vl"), seed=0)


def make_model(base, **kw):
    from evta.models.qwen3vl import Qwen3VLRewardConfig, Qwen3VLRewardModel

    torch.manual_seed(kw.pop("seed", 0))
    cfg = Qwen3VLRewardConfig(base_model=str(base), local_files_only=True, cameras=CAMERAS, image_size=(64, 64),
                              **kw)
    return Qwen3VLRewardModel(cfg)


def episode(seed, frames=9, success=True, size=48):
    rng = np.random.default_rng(seed)
    obs = {k: rng.integers(0, 256, (frames, size, size, 3), dtype=np.uint8) for k in CAMERAS}
    return Episode(task="push the puck to the goal" if seed % 2 else "open the drawer", observations=obs,
                   success=success, name=f"ep{seed}")


def test_cached_vision_scoring_equals_the_processor_path(tiny_base):
    model = make_model(tiny_base).eval()
    ep = episode(1, frames=12)
    anchors = np.array([0, 1, 4, 11])  # 1, 1, 3 and 5 valid frames: padding is left out of the sequence
    idx = window_indices(anchors, model.window, model.stride)
    frames, local = compact(idx)
    features = model.encode_frames(model.frames_to_tensors(ep.observations, frames))
    assert features.shape == (len(frames), 2 * model.tokens_per_image, model.hidden_size * (1 + model.num_deepstack))
    windows, mask = model.windows_from_features(features, local)
    with torch.no_grad():
        cached = model.score_features([ep.task] * len(anchors), windows, mask)
        windows_images = [[{k: ep.observations[k][j] for k in CAMERAS} for j in row if j >= 0] for row in idx]
        direct = model.score_direct([ep.task] * len(anchors), windows_images)
        # The same frames in another order are another input: the comparison can fail.
        swapped = model.score_direct([ep.task], [windows_images[-1][::-1]])
    assert torch.allclose(cached, direct, atol=1e-5), (cached, direct)
    assert cached.std() > 1e-4  # different windows give different p
    assert abs(float(swapped[0]) - float(direct[-1])) > 1e-5
    # predict() (per-frame cache over the whole episode) agrees with the direct path at the same anchors
    assert np.allclose(model.predict(ep, anchors), direct.numpy(), atol=1e-5)


def test_full_path_td_step_save_load_identical(tiny_base, tmp_path):
    from evta.models.qwen3vl import Qwen3VLRewardModel, Qwen3VLTarget
    from evta.training.config import TrainConfig
    from evta.training.trainer import train

    model = make_model(tiny_base)
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert "reward_embedding" in trainable and "head.weight" in trainable
    assert all(".online." in n for n in trainable if "lora" in n) and not any("visual" in n for n in trainable)
    assert sum("lora_A.online" in n for n in trainable) == 2 * 7  # 2 layers x (q, k, v, o, gate, up, down)
    target = model.make_target()
    assert isinstance(target, Qwen3VLTarget) and list(target.parameters()) == []

    episodes = [episode(s, frames=7, success=s % 2 == 0) for s in range(4)]
    before = model.predict(episodes[0])
    before_target = target.predict(episodes[0])
    assert np.allclose(before, before_target, atol=1e-6)  # θ⁻ starts equal to θ
    cfg = TrainConfig(method="td", window=5, stride=2, epochs=1, batch_size=8, chunk=4, lr=5e-3, ema_every=1,
                      ema_alpha=0.5, progress_bar=False, text_encoder="hash", obs_set="cameras")
    train(episodes, cfg, model=model)
    after = model.predict(episodes[0])
    assert np.abs(after - before).max() > 1e-4  # the TD steps changed the model
    assert np.all((after > 0) & (after < 1))

    model.save_pretrained(tmp_path / "ckpt", include_target=True)
    names = sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert names == ["adapter.safetensors", "config.json"]
    from safetensors import safe_open

    with safe_open(str(tmp_path / "ckpt" / "adapter.safetensors"), "pt") as fh:
        keys = list(fh.keys())
    assert all(k.startswith(("online.", "target.")) for k in keys) and not any("visual" in k for k in keys)
    assert sum(fh_k.startswith("online.lora.") for fh_k in keys) == 2 * 2 * 7  # A and B per LoRA layer
    header = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert header["protocol"]["window"] == 5 and header["protocol"]["cameras"] == list(CAMERAS)
    assert header["base_model"]["name_or_path"] == str(tiny_base)

    loaded = Qwen3VLRewardModel.from_pretrained(tmp_path / "ckpt", expect={"window": 5, "stride": 2})
    assert np.array_equal(loaded.predict(episodes[0]), after)
    # the EMA target adapter came back too
    t_saved = model.trainable_state("target")
    t_loaded = loaded.trainable_state("target")
    assert all(torch.equal(t_saved[k], t_loaded[k]) for k in t_saved)


def test_ema_update_moves_target_toward_online(tiny_base):
    model = make_model(tiny_base)
    target = model.make_target()
    with torch.no_grad():
        model.head.bias.add_(1.0)
        for p, _ in model._online_target_pairs:
            p.add_(0.1)
    old = model.target_head_bias.clone()
    model.ema_update(target, 0.25)
    assert torch.allclose(model.target_head_bias, old + 0.25)
    p, p_t = model._online_target_pairs[0]
    assert torch.allclose(p_t, p - 0.075, atol=1e-6)
    assert p.requires_grad and not p_t.requires_grad


def test_protocol_and_base_mismatch_raise(tiny_base, tmp_path):
    from evta.models.qwen3vl import Qwen3VLRewardModel
    from evta.models.tiny_qwen import build_tiny_qwen3vl

    model = make_model(tiny_base)
    model.save_pretrained(tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="protocol mismatch on 'stride'"):
        Qwen3VLRewardModel.from_pretrained(tmp_path / "ckpt", expect={"stride": 3})
    with pytest.raises(CheckpointError, match="cameras"):
        Qwen3VLRewardModel.from_pretrained(tmp_path / "ckpt", expect={"cameras": ["gripperPOV", "corner"]})
    other = build_tiny_qwen3vl(tmp_path / "other-base", seed=1)  # same architecture, other weights
    with pytest.raises(CheckpointError, match="not the model this checkpoint was trained on"):
        Qwen3VLRewardModel.from_pretrained(tmp_path / "ckpt", base_model=str(other))
    with pytest.raises(ValueError, match="cannot override"):
        Qwen3VLRewardModel.from_pretrained(tmp_path / "ckpt", window=3)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "adapter.safetensors").write_bytes(b"\x80\x04not a safetensors file")
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        Qwen3VLRewardModel.from_pretrained(tmp_path / "bad")


def test_bad_episode_names_the_field(tiny_base):
    model = make_model(tiny_base)
    ep = episode(0)
    ep.observations.pop("gripperPOV")
    with pytest.raises(ValueError, match=r"episode 'ep0'.*observations.*gripperPOV"):
        model.predict(ep)


def test_train_accelerate_one_process_with_adapter_target(tiny_base, tmp_path):
    from evta.training.config import TrainConfig
    from evta.training.distributed import AccelerateConfig, load_model, train_accelerate
    from evta.training.presets import PAPER_PRESET

    model = make_model(tiny_base, lora_dropout=0.0)
    eps = [episode(s, frames=6, success=s % 2 == 0) for s in range(2)]
    before = model.predict(eps[0])
    cfg = TrainConfig(method="td", window=5, stride=2, epochs=1, batch_size=4, chunk=2, lr=5e-3, ema_every=1,
                      progress_bar=False, out_dir=str(tmp_path / "run"), obs_set="cameras")
    trained = train_accelerate(eps, cfg, model=model, acc=AccelerateConfig(cpu=True, grad_accum=2,
                                                                           gradient_checkpointing=True))
    assert np.abs(trained.predict(eps[0]) - before).max() > 1e-4
    reloaded = load_model(tmp_path / "run" / "model", expect={"window": 5})
    assert np.allclose(reloaded.predict(eps[0]), trained.predict(eps[0]), atol=1e-6)
    # the paper preset is the paper's configuration
    paper = PAPER_PRESET.train_config()
    assert (paper.window, paper.stride, paper.ema_every, paper.ema_alpha, paper.lr, paper.batch_size,
            paper.epochs, paper.weight_decay, paper.grad_clip) == (5, 2, 16, 0.1, 1e-5, 32, 5, 0.01, 0.5)
    assert paper.obs_set == "cameras"  # images only, as the paper's model
    mcfg = PAPER_PRESET.model_config(cameras=CAMERAS)
    assert (mcfg.base_model, mcfg.lora_rank, mcfg.lora_alpha, mcfg.lora_dropout) == \
        ("Qwen/Qwen3-VL-4B-Instruct", 16, 32, 0.05)


def test_every_trainable_weight_gets_a_gradient(tiny_base):
    """What lets DDP skip its unused-parameter search for this backbone (``all_trainable_weights_used``)."""
    model = make_model(tiny_base).train()
    assert model.all_trainable_weights_used
    ep = episode(3, frames=6)
    idx = window_indices(np.array([1, 5]), model.window, model.stride)
    frames, local = compact(idx)
    features = model.encode_frames(model.frames_to_tensors(ep.observations, frames))
    windows, mask = model.windows_from_features(features, local)
    model.score_features([ep.task] * 2, windows, mask).sum().backward()
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    assert trainable
    # in the graph (LoRA's A weights get an exact zero gradient while B is still at its zero init)
    missing = [n for n, p in trainable if p.grad is None]
    assert not missing, missing


def test_a_td_step_encodes_the_frames_of_x_t_and_x_t_plus_once(tiny_base):
    """The vision tower is frozen and shared: one pass over the union of x_t's and x_t⁺'s frames gives the
    loss and gradients of separate passes, with fewer frames encoded."""
    from evta.training.batching import build_batch, config_epoch_chunks, shares_frame_features
    from evta.training.config import TrainConfig
    from evta.training.objectives.loss import loss_and_stats
    from evta.training.source import EpisodeSource

    model = make_model(tiny_base, lora_dropout=0.0)
    assert shares_frame_features(model)
    target = model.make_target()
    eps = [episode(s, frames=7, success=s % 2 == 0) for s in range(2)]
    cfg = TrainConfig(method="td", window=5, stride=2, batch_size=4, chunk=2, obs_set="cameras", anchor_every=0)
    source = EpisodeSource(eps, 4)
    chunks = config_epoch_chunks(source, [0, 1], cfg, 0)[:2]
    encoded = []
    real_encode = model.encode_frames
    model.encode_frames = lambda frames: encoded.append(len(next(iter(frames.values())))) or real_encode(frames)
    results = []
    for shared in (False, True):
        encoded.clear()
        model.zero_grad(set_to_none=True)
        batch = build_batch(source, chunks, cfg, model.observation_keys, shared=shared)
        loss, _ = loss_and_stats(model, target, batch, cfg)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        results.append((float(loss.detach()), grads, sum(encoded), len(encoded)))
    (loss_a, grads_a, frames_a, calls_a), (loss_b, grads_b, frames_b, calls_b) = results
    assert abs(loss_a - loss_b) < 1e-6 and grads_a.keys() == grads_b.keys() and grads_a
    for n in grads_a:
        assert torch.allclose(grads_a[n], grads_b[n], atol=1e-6), n
    assert calls_a == 2 and calls_b == 1 and frames_b < frames_a


def test_the_next_batch_is_preprocessed_in_a_background_thread(tiny_base):
    """Prefetch moves image preprocessing off the step: the images of every batch are prepared by a thread
    other than the one stepping the model, and the trained weights equal those of the unprefetched run."""
    import threading

    from evta.training.config import AccelerateConfig, TrainConfig
    from evta.training.trainer import train

    eps = [episode(s, frames=7, success=s % 2 == 0) for s in range(2)]
    cfg = TrainConfig(method="td", window=5, stride=2, epochs=1, batch_size=4, chunk=2, lr=5e-3, ema_every=1,
                      progress_bar=False, obs_set="cameras", anchor_every=0)
    runs = {}
    for prefetch in (False, True):
        model = make_model(tiny_base, lora_dropout=0.0)
        threads = []
        real = model.prepare_frames
        model.prepare_frames = lambda frames, real=real, seen=threads: seen.append(threading.current_thread()) or real(frames)
        trained = train(eps, cfg, model=model, acc=AccelerateConfig(cpu=True, prefetch=prefetch))
        runs[prefetch] = (trained.checkpoint_state(), threads)
    (plain, plain_threads), (ahead, ahead_threads) = runs[False], runs[True]
    assert len(plain_threads) == len(ahead_threads) >= 2
    assert all(t is threading.main_thread() for t in plain_threads)
    assert not any(t is threading.main_thread() for t in ahead_threads)
    assert plain.keys() == ahead.keys()
    for k in plain:
        assert torch.equal(plain[k], ahead[k]), k
