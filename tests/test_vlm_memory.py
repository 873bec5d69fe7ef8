"""The one-GPU memory estimate of a Qwen3-VL TD step: exact weight, LoRA and optimiser bytes, activation
bytes per token within 25% of what saved-tensor hooks measure (tiny and small widths), the micro-batch plan
and the out-of-memory advice."""

from __future__ import annotations

import dataclasses

import pytest

pytest.importorskip("transformers")
pytest.importorskip("peft")
torch = pytest.importorskip("torch")

pytestmark = pytest.mark.vlm
CAMERAS = ("corner", "gripperPOV")


def make(base, **kw):
    from evta.models.qwen3vl import Qwen3VLRewardConfig, Qwen3VLRewardModel

    torch.manual_seed(0)
    return Qwen3VLRewardModel(Qwen3VLRewardConfig(base_model=str(base), local_files_only=True, cameras=CAMERAS,
                                                  image_size=(64, 64), **kw))


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    from evta.models.memory import SMALL_TEXT, SMALL_VISION
    from evta.models.tiny_qwen import build_tiny_qwen3vl

    torch.set_num_threads(1)
    return {"tiny": build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny")),
            "small": build_tiny_qwen3vl(tmp_path_factory.mktemp("small"), text=SMALL_TEXT, vision=SMALL_VISION)}


@pytest.mark.parametrize("size", ["tiny", "small"])
@pytest.mark.parametrize("checkpointing", [False, True])
def test_activation_bytes_per_token_within_25_percent(bases, size, checkpointing):
    from evta.models.memory import compare_activations

    result = compare_activations(make(bases[size], gradient_checkpointing=checkpointing))
    assert result["checkpointing"] is checkpointing
    assert 0.75 <= result["ratio"] <= 1.25, result


def test_weights_lora_and_optimizer_bytes_exact(bases):
    from evta.models.memory import estimate_memory
    from evta.models.tiny_qwen import TINY_TEXT

    model = make(bases["tiny"])
    est = estimate_memory(model)
    d, inter, layers, r = TINY_TEXT["hidden_size"], TINY_TEXT["intermediate_size"], 2, 16
    q, kv = TINY_TEXT["num_attention_heads"] * 8, TINY_TEXT["num_key_value_heads"] * 8
    shapes = [(d, q), (d, kv), (d, kv), (q, d), (d, inter), (d, inter), (inter, d)]  # q k v o gate up down
    lora = layers * sum(r * (i + o) for i, o in shapes)
    assert est.trainable == 4 * (lora + d + d + 1)  # float32: LoRA, [REWARD], head weight and bias
    # every tensor of the module tree once (the model reaches the base through two paths)
    unique = {t.data_ptr(): t for t in model.state_dict(keep_vars=True).values()}
    assert len(unique) < len(model.state_dict())
    persistent = set(model.state_dict())
    transient = {b.data_ptr(): b for n, b in model.named_buffers() if n not in persistent}  # e.g. rotary inv_freq
    assert transient
    assert est.weights == sum(t.numel() * t.element_size() for t in {**unique, **transient}.values())
    # AdamW's state after a real step, byte for byte
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-3)
    for p in params:
        p.grad = torch.ones_like(p)
    opt.step()
    held = sum(t.numel() * t.element_size() for s in opt.state.values() for t in s.values())
    assert est.optimizer == held


def test_plan_and_out_of_memory_advice(bases):
    from evta.models.memory import (
        GIB,
        MemoryEstimate,
        plan_micro_batches,
        plan_training_memory,
        with_oom_advice,
    )
    from evta.training.config import AccelerateConfig, TrainConfig

    # 4B-like numbers: 9 GiB of weights, 8 MB/token, 750 tokens a window, on an 80 GiB card
    est = MemoryEstimate(weights=9 * GIB, trainable=10 ** 8, optimizer=2 * 10 ** 8, activation_per_token=8.1e6,
                         activation_per_token_checkpointed=1.9e5, recompute_per_token=2.3e5, tokens_per_window=750)
    plan = plan_micro_batches(est, 32, 80 * GIB)
    assert (plan.micro_batch, plan.grad_accum, plan.checkpointing) == (8, 4, False)
    assert est.total(8) <= 0.85 * 80 * GIB < est.total(16)
    plan = plan_micro_batches(dataclasses.replace(est, activation_per_token=8.1e7), 32, 80 * GIB)
    assert plan.checkpointing and plan.micro_batch * plan.grad_accum == 32
    with pytest.raises(MemoryError, match="--image-size"):
        plan_micro_batches(est, 32, 8 * GIB)
    assert plan_micro_batches(est, 32, None).grad_accum == 1  # unknown memory: one pass

    @with_oom_advice
    def step():
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    with pytest.raises(MemoryError, match=r"--grad-accum N.*--gradient-checkpointing.*Tried to allocate"):
        step()
    # On CPU the plan prints the estimate and changes nothing
    said = []
    acc = AccelerateConfig()
    assert plan_training_memory(make(bases["tiny"]), TrainConfig(batch_size=4, chunk=1, anchor_every=0),
                                acc, 1, said.append) is acc
    assert len(said) == 1 and said[0].startswith("memory estimate: weights") and "x 4 windows" in said[0]
