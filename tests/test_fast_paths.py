"""The speed levers change work, not results: the last layer at the [REWARD] row only, task embeddings kept
per task, and bf16 autocast as an opt-in of the training step."""

import dataclasses

import numpy as np
import pytest
import torch

from evta.models.reward_model import RewardModel
from evta.training.batching import build_batch, epoch_chunks
from evta.training.config import TrainConfig
from evta.training.objectives.loss import loss_and_stats
from evta.training.prepare import build_model
from evta.training.source import EpisodeSource
from test_model import _episode

TASKS = ["push the puck to the goal", "open the drawer", "push the puck to the goal", "close the door"]


def _windows(model, n=4, length=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(n, length, model.frame_tokens, model.config.d_model, generator=g)
    mask = torch.ones(n, length, dtype=torch.bool)
    mask[0, :3] = False  # left padding, as at an episode's start
    mask[2, :1] = False
    return feats, mask


@pytest.mark.parametrize("n_layers", [1, 2])
@pytest.mark.parametrize("norm_first", [True, False])
def test_reward_row_only_equals_the_full_stack(n_layers, norm_first):
    torch.manual_seed(0)
    model = RewardModel.for_episodes([_episode()], text_encoder="hash", d_model=32, n_layers=n_layers)
    for layer in model.temporal.layers:
        layer.norm_first = norm_first
    feats, mask = _windows(model)
    for mode in (model.train, model.eval):
        mode()
        full, fast = [], []
        for row_only, out in ((False, full), (True, fast)):
            model.reward_row_only = row_only
            model.zero_grad()
            f = feats.clone().requires_grad_(True)
            p = model.score_features(TASKS, f, mask)
            p.sum().backward()
            out += [p.detach(), f.grad.clone(), model.head[0].weight.grad.clone()]
        for a, b in zip(full, fast):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_row_only_is_less_work():
    from torch.utils.flop_counter import FlopCounterMode

    # train mode (dropout is 0): in eval mode torch's fused encoder-layer kernel hides its FLOPs from the counter
    model = RewardModel.for_episodes([_episode()], text_encoder="hash", d_model=32, n_layers=2).train()
    feats, mask = _windows(model, length=5)
    counted = {}
    for row_only in (False, True):
        model.reward_row_only = row_only
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model.score_features(TASKS, feats, mask)
        counted[row_only] = counter.get_total_flops()
    assert counted[True] < 0.85 * counted[False]


def test_task_embeddings_are_cached_per_task_and_give_the_same_tokens():
    torch.manual_seed(0)
    model = RewardModel.for_episodes([_episode()], text_encoder="hash", d_model=32, n_layers=1)
    from evta.models.text import embed_texts

    plain = model.text_proj(torch.from_numpy(embed_texts(TASKS, "hash"))).detach()  # one embedding per window
    cached = model.task_tokens(TASKS).detach()
    torch.testing.assert_close(plain, cached)
    assert set(model._task_embeddings) == set(TASKS)  # one entry per distinct task
    torch.testing.assert_close(plain[0], plain[2])
    single = model.task_tokens([TASKS[1]] * 3)
    assert single.shape == (3, 32)
    torch.testing.assert_close(single[1].detach(), plain[1])
    # the text projection is trained: gradients reach it through the cached path
    model.zero_grad()
    model.task_tokens(TASKS).sum().backward()
    assert model.text_proj.weight.grad is not None and model.text_proj.weight.grad.abs().sum() > 0
    model.to(torch.float64)  # moving the model drops the cache (its tensors would be on the old device/dtype)
    assert model._task_embeddings == {}


def test_target_copy_keeps_working_after_the_cache_is_filled():
    model = RewardModel.for_episodes([_episode()], text_encoder="hash", d_model=32, n_layers=1).eval()
    p = model.predict(_episode())
    target = model.make_target()
    np.testing.assert_allclose(target.predict(_episode()), p, rtol=1e-5, atol=1e-6)


def test_precision_is_checked():
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp16")


@pytest.mark.parametrize("precision", ["bf16-target", "bf16"])
def test_bf16_training_step_stays_close_to_fp32(precision):
    episodes = [_episode(frames=23, seed=s, frame_skip=2) for s in range(3)]
    cfg = TrainConfig(method="td", text_encoder="hash", d_model=32, n_layers=1, anchor_every=0, chunk=4,
                      batch_size=8, progress_bar=False)
    source = EpisodeSource(episodes)
    ids = list(range(len(episodes)))
    torch.manual_seed(0)
    model = build_model(source, ids, cfg)
    target = model.make_target()
    chunks = epoch_chunks(source, ids, cfg.chunk, 0, 0, cfg.stride)[:2]
    batch = build_batch(source, chunks, cfg, model.observation_keys)
    losses = {}
    for name, c in (("fp32", cfg), (precision, dataclasses.replace(cfg, precision=precision))):
        model.zero_grad()
        loss, stats = loss_and_stats(model, target, batch, c)
        loss.backward()
        assert loss.dtype == torch.float32 and torch.isfinite(loss)
        losses[name] = (float(loss.detach()), stats["target_mean"], stats["pred_mean"])
    (l32, y32, p32), (l16, y16, p16) = losses["fp32"], losses[precision]
    assert abs(y16 - y32) < 0.02 and abs(p16 - p32) < 0.02 and abs(l16 - l32) < 0.02


@pytest.mark.parametrize("size", [64, 48, 96])
def test_encoder_skips_only_an_identity_pool(size):
    from evta.models.reward_model import ConvEncoder

    torch.manual_seed(0)
    enc = ConvEncoder((8, 8, 8, 8), 16)
    images = torch.randint(0, 255, (3, size, size, 3), dtype=torch.uint8)
    x = images.permute(0, 3, 1, 2).float().div(255.0).sub(0.5)
    expected = enc.proj(enc.pool(enc.conv(x)).flatten(1))
    torch.testing.assert_close(enc(images), expected)


def test_encoder_micro_batches_change_no_result():
    from evta.models.reward_model import ConvEncoder

    torch.manual_seed(0)
    enc = ConvEncoder((8, 16, 16, 16), 16)
    images = torch.randint(0, 255, (37, 64, 64, 3), dtype=torch.uint8)
    enc.micro_batch = 0
    whole = enc(images)
    (gw,) = torch.autograd.grad(whole.square().sum(), enc.conv[0].weight)
    enc.micro_batch = 8  # 5 calls, the last one of 5 images
    parts = enc(images)
    (gp,) = torch.autograd.grad(parts.square().sum(), enc.conv[0].weight)
    torch.testing.assert_close(parts, whole, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gp, gw, rtol=1e-3, atol=1e-4)  # the batch sum runs in another order
