"""How much memory a Qwen3-VL TD step needs, before it runs: weights, LoRA state and activations.

``estimate_memory(model, ...)`` counts

* **weights**: every parameter and buffer of the model (the frozen base, both LoRA adapters, the
  ``[REWARD]`` vectors and heads), exact;
* **trainable / gradients / optimiser**: the trainable parameters, one gradient each, and AdamW's two
  moments per parameter (same dtype) plus its one-element ``step`` per tensor, exact;
* **activations**: what autograd keeps for backward in the online pass, per sequence position
  (:func:`activation_bytes_per_token`, from the decoder's shapes), times the tokens of a micro-batch.
  Activation checkpointing keeps one hidden state per layer instead and recomputes the rest in backward,
  plus one layer's worth at a time.

:func:`measure_activation_bytes` measures the same quantity with ``torch.autograd.graph.saved_tensors_hooks``
(every tensor saved for backward, each storage once, parameters excluded): the test and ``bench/bench_memory.py``
compare the two. :func:`plan_micro_batches` picks the micro-batch size (accumulated to the batch) and
whether to checkpoint from the estimate and the memory available.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import torch

GIB = 1024 ** 3


def _text_config(model: Any) -> Any:
    return model.qwen.config.text_config


def activation_bytes_per_token(model: Any, dtype: torch.dtype | None = None, checkpointing: bool = False) -> float:
    """Bytes autograd saves per sequence position in the online language-model pass.

    Per decoder layer, in the compute dtype (``b`` bytes), from the ops a Qwen3 layer runs with LoRA
    (dropout on) on its seven projections:

    * width ``D`` (hidden): the residual stream and the two RMSNorms' inputs and outputs (their float32
      statistics are counted as ``b``-wide: the norms save their upcast input), the attention and MLP
      LoRA inputs after dropout and the dropout masks, the o-projection input, ~17 vectors;
    * width ``I`` (MLP): gate, up, their activation and product, and the down projection's LoRA input, 5;
    * width ``r`` (LoRA rank): each projection's ``lora_A`` output, 7;
    * query width ``H·d`` and key/value width ``H_kv·d``: the projections before and after the q/k
      norms and rotary embedding, and the attention output, 4 each (plus the attention's log-sum-exp).

    With ``checkpointing``, only each layer's input hidden state (``D``) is kept through the forward pass
    (:func:`recompute_bytes_per_token` is the one layer recomputed at a time in backward).
    """
    cfg = _text_config(model)
    b = torch.finfo(dtype or next(model.qwen.parameters()).dtype).bits // 8
    d, layers = cfg.hidden_size, cfg.num_hidden_layers
    final = b * 2 * d  # the final norm's input and output
    if checkpointing:
        return layers * b * d + final
    return layers * _layer_bytes(model, b) + final


def _layer_bytes(model: Any, b: int) -> float:
    cfg = _text_config(model)
    d, inter = cfg.hidden_size, cfg.intermediate_size
    head_dim = getattr(cfg, "head_dim", None) or d // cfg.num_attention_heads
    q, kv = cfg.num_attention_heads * head_dim, cfg.num_key_value_heads * head_dim
    r = model.config.lora_rank
    return b * (17 * d + 5 * inter + 7 * r + 4 * q + 4 * kv) + 4 * (cfg.num_attention_heads + 6)


def recompute_bytes_per_token(model: Any, dtype: torch.dtype | None = None) -> float:
    """With activation checkpointing: one decoder layer's saved tensors, held while backward recomputes it."""
    return _layer_bytes(model, torch.finfo(dtype or next(model.qwen.parameters()).dtype).bits // 8)


def tokens_per_window(model: Any, task: str = "", frames: int | None = None) -> int:
    """Sequence positions of one window: prompt, ``frames`` frames' images (default: the whole window), suffix."""
    frames = model.window if frames is None else frames
    per_frame = len(model.config.cameras) * (model.tokens_per_image + 2)
    return len(model._prefix(task)) + frames * per_frame + len(model._suffix)


def _bytes(tensors: Any) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


@dataclasses.dataclass
class MemoryEstimate:
    weights: int
    """Every parameter and buffer (exact)."""
    trainable: int
    """The trainable parameters (online LoRA, ``[REWARD]``, head; exact); gradients take as much again."""
    optimizer: int
    """AdamW's state: two moments per trainable parameter plus one ``step`` scalar per tensor (exact)."""
    activation_per_token: float
    """Bytes saved for backward per sequence position (estimate)."""
    activation_per_token_checkpointed: float
    """The same with activation checkpointing: each layer's input only."""
    recompute_per_token: float
    """With checkpointing: the one layer backward recomputes at a time."""
    tokens_per_window: int
    """Positions of one x_t window (the TD target pass on x_t⁺ runs without gradient)."""

    @property
    def fixed(self) -> int:
        """Bytes that do not depend on the batch: weights, gradients, optimiser state."""
        return self.weights + self.trainable + self.optimizer

    def activations(self, micro_batch: int, checkpointing: bool = False) -> int:
        per = (self.activation_per_token_checkpointed + self.recompute_per_token) if checkpointing \
            else self.activation_per_token
        return int(per * self.tokens_per_window * micro_batch)

    def total(self, micro_batch: int, checkpointing: bool = False) -> int:
        return self.fixed + self.activations(micro_batch, checkpointing)

    def describe(self, micro_batch: int, checkpointing: bool = False) -> str:
        return (f"memory estimate: weights {self.weights / GIB:.2f} GiB, LoRA + gradients + AdamW "
                f"{(self.trainable * 2 + self.optimizer) / GIB:.3f} GiB, activations "
                f"{self.activations(1, checkpointing) / self.tokens_per_window:.0f} B/token x {self.tokens_per_window} tokens x {micro_batch} windows = "
                f"{self.activations(micro_batch, checkpointing) / GIB:.2f} GiB"
                f"{' (activation checkpointing)' if checkpointing else ''}; total "
                f"{self.total(micro_batch, checkpointing) / GIB:.2f} GiB")


def estimate_memory(model: Any, task: str = "", dtype: torch.dtype | None = None) -> MemoryEstimate:
    """The :class:`MemoryEstimate` of a TD step of ``model`` (a Qwen3-VL reward model) with AdamW."""
    params = list(model.parameters())
    trainable = [p for p in params if p.requires_grad]
    weights = _bytes(params) + _bytes(model.buffers())
    return MemoryEstimate(
        weights=weights, trainable=_bytes(trainable),
        optimizer=2 * _bytes(trainable) + 4 * len(trainable),
        activation_per_token=activation_bytes_per_token(model, dtype),
        activation_per_token_checkpointed=activation_bytes_per_token(model, dtype, checkpointing=True),
        recompute_per_token=recompute_bytes_per_token(model, dtype),
        tokens_per_window=tokens_per_window(model, task))


def measure_activation_bytes(model: Any, tasks: Sequence[str], features: torch.Tensor, mask: torch.Tensor) -> int:
    """Bytes autograd saves in one online ``score_features`` pass (each storage once, parameters excluded)."""
    skip = {p.untyped_storage().data_ptr() for p in model.parameters()}
    skip |= {b.untyped_storage().data_ptr() for b in model.buffers()}
    saved: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in skip:
            saved[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        p = model.score_features(list(tasks), features, mask)
    del p
    return sum(saved.values())


@dataclasses.dataclass
class MicroBatchPlan:
    micro_batch: int
    grad_accum: int
    checkpointing: bool
    estimate_bytes: int
    available_bytes: int | None

    def describe(self) -> str:
        have = "unknown" if self.available_bytes is None else f"{self.available_bytes / GIB:.1f} GiB"
        return (f"micro-batch {self.micro_batch} x {self.grad_accum} accumulation steps, activation checkpointing "
                f"{'on' if self.checkpointing else 'off'}: estimated {self.estimate_bytes / GIB:.2f} GiB of {have}")


def plan_micro_batches(estimate: MemoryEstimate, batch: int, available: int | None, headroom: float = 0.85,
                       min_micro_batch: int = 4) -> MicroBatchPlan:
    """The micro-batch (a divisor of ``batch``, accumulated to it) and checkpointing setting whose estimate
    fits ``headroom·available``: the largest micro-batch without activation checkpointing when it holds at
    least ``min_micro_batch`` windows (or the whole batch), else the larger of that and the largest with
    checkpointing (small micro-batches leave a GPU idle; recomputation costs about one more forward pass).
    ``available=None`` (unknown, e.g. on CPU): the whole batch at once. Raises :class:`MemoryError` when not
    even one window fits with checkpointing."""
    if available is None:
        return MicroBatchPlan(batch, 1, False, estimate.total(batch), None)
    budget = headroom * available
    divisors = [m for m in range(batch, 0, -1) if batch % m == 0]

    def largest(checkpointing: bool) -> int:
        return next((m for m in divisors if estimate.total(m, checkpointing) <= budget), 0)

    plain, recompute = largest(False), largest(True)
    if plain >= min(batch, min_micro_batch) or (plain and plain >= recompute):
        m, checkpointing = plain, False
    elif recompute:
        m, checkpointing = recompute, True
    else:
        raise MemoryError(f"{estimate.describe(1, True)}: more than {budget / GIB:.1f} GiB ({headroom:.0%} of "
                          f"{available / GIB:.1f} GiB available) even for one window with activation "
                          "checkpointing; use a GPU with more memory, smaller images (--image-size), a shorter "
                          "window, or --dtype bfloat16")
    return MicroBatchPlan(m, batch // m, checkpointing, estimate.total(m, checkpointing), available)


def plan_training_memory(model: Any, cfg: Any, acc: Any, world: int, say: Any = print,
                         device: torch.device | None = None) -> Any:
    """Before training one process with a Qwen3-VL model: print the memory estimate, and where the batch
    would not fit the GPU in one pass, return ``acc`` with micro-batches (accumulated to ``cfg.batch_size``)
    and activation checkpointing chosen from it. Other backbones, several processes, an explicit
    ``grad_accum`` or ``gradient_checkpointing``, or ``acc.memory_plan = False`` leave ``acc`` as it is."""
    if not getattr(acc, "memory_plan", True) or getattr(model, "qwen", None) is None:
        return acc
    from evta.training.batching import chunks_per_step

    chunks = chunks_per_step(cfg)
    windows_per_chunk = 1 if cfg.anchor_every else cfg.chunk
    device = torch.device(device) if device is not None else model.device
    estimate = estimate_memory(model, dtype=torch.bfloat16 if device.type == "cuda" else None)
    explicit = acc.grad_accum != 1 or acc.gradient_checkpointing or world != 1
    if explicit or device.type != "cuda":
        micro = max(1, -(-chunks // (acc.grad_accum * world)))  # chunks per micro-batch and process
        say(estimate.describe(micro * windows_per_chunk, acc.gradient_checkpointing))
        return acc
    total = torch.cuda.mem_get_info(device)[1]
    per_chunk = dataclasses.replace(estimate, tokens_per_window=estimate.tokens_per_window * windows_per_chunk)
    plan = plan_micro_batches(per_chunk, chunks, total)
    say(estimate.describe(plan.micro_batch * windows_per_chunk, plan.checkpointing))
    say(f"memory plan: {plan.describe()} (--grad-accum / --gradient-checkpointing override it)")
    return dataclasses.replace(acc, grad_accum=plan.grad_accum, gradient_checkpointing=plan.checkpointing)


OOM_ADVICE = ("out of memory during training; options that lower it: --grad-accum N (micro-batches of "
              "batch_size/N windows, the same step), --gradient-checkpointing (recompute activations in "
              "backward), a smaller --image-size or --window, --dtype bfloat16, or a GPU with more memory")


def with_oom_advice(fn: Any) -> Any:
    """Re-raise an out-of-memory error of ``fn`` as a :class:`MemoryError` that names the options fixing it."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except torch.OutOfMemoryError as exc:
            raise MemoryError(f"{OOM_ADVICE} ({str(exc).splitlines()[0] if str(exc) else 'OutOfMemoryError'})") \
                from exc

    return wrapper


SMALL_TEXT = dict(hidden_size=128, intermediate_size=384, num_hidden_layers=4, num_attention_heads=4,
                  num_key_value_heads=2, head_dim=32)
"""A "small" language model for checking the estimate at a second set of widths (the tiny one is
:data:`evta.models.tiny_qwen.TINY_TEXT`)."""
SMALL_VISION = dict(depth=2, hidden_size=64, intermediate_size=128, num_heads=4, num_position_embeddings=64,
                    deepstack_visual_indexes=[0, 1])


def compare_activations(model: Any, windows: int = 4, frames: int = 12, task: str = "open the drawer",
                        seed: int = 0) -> dict[str, float]:
    """Estimated and measured (saved-tensor hooks) activation bytes per token of one online pass over
    ``windows`` full windows of random images, with the model's current checkpointing setting."""
    import numpy as np

    from evta.data.windows import compact, window_indices

    rng = np.random.default_rng(seed)
    h, w = model.config.image_size
    obs = {k: rng.integers(0, 256, (frames, h, w, 3), dtype=np.uint8) for k in model.config.cameras}
    anchors = np.arange(frames - 1, frames - 1 - windows, -1)
    idx = window_indices(anchors, model.window, model.stride)
    if (idx < 0).any():
        raise ValueError(f"compare_activations: {frames} frames leave padding in the windows; use more frames")
    uniq, local = compact(idx)
    features = model.encode_frames(model.frames_to_tensors(obs, uniq))
    batch, mask = model.windows_from_features(features, local)
    was = model.training
    model.train()
    try:
        measured = measure_activation_bytes(model, [task] * windows, batch, mask)
    finally:
        model.train(was)
    checkpointing = bool(getattr(model.qwen, "is_activation_checkpointing", None)
                         if hasattr(model.qwen, "is_activation_checkpointing")
                         else model.qwen.is_gradient_checkpointing)  # transformers < 5.x: the older name
    tokens = windows * tokens_per_window(model, task)
    estimated = activation_bytes_per_token(model, checkpointing=checkpointing)
    return {"checkpointing": checkpointing, "tokens": tokens, "measured_per_token": measured / tokens,
            "estimated_per_token": estimated, "ratio": estimated / (measured / tokens)}
