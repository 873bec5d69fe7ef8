"""One short check of the Qwen3-VL reward model on one GPU: where a TD step's time goes, against a plain LoRA fine-tune.

    python bench/gpu_check.py --busy-ok          # CUDA: Qwen3-VL-4B shapes, random weights, bf16
    python bench/gpu_check.py --tiny             # the tiny config (the default without CUDA), on CPU

The model is built on the target device from a config alone, with random weights (no download): the
shapes of Qwen3-VL-4B-Instruct's published config.json (a 36-layer, 2560-wide language model with a tied
151,936-row embedding and a 24-layer, 1024-wide vision tower: 4.44B parameters as built here;
transformers' ``Qwen3VLConfig`` defaults are another shape) or :mod:`evta.models.tiny_qwen`'s tiny sizes,
with the tiny byte-level tokenizer and Qwen3-VL's image preprocessing (patch 16, merge 2). Only speed and
memory mean anything. Measured, in this order (``--max-seconds`` skips what would not finish in time; the
table and the JSON say what was skipped):

1. **evta TD step** (the paper preset's objective through :func:`evta.training.objectives.loss.loss_and_stats`, LoRA on
   the language model, ``[REWARD]`` head, EMA target adapter; ``--batch`` independent anchors, w 5, s 2,
   two cameras), median over ``--steps`` steps after ``--warmup``, split into: preprocessing (images →
   processor tensors, once for the frames of x_t and x_t⁺ together, as the training loop does), target
   pass (language model on x_t⁺, no grad), online forward (the frozen vision tower's one pass over those
   frames + language model on x_t, the loss), backward, optimizer step (gradient
   clip + AdamW). Each part is timed from outside the model, with ``torch.cuda.synchronize()`` around it.
   The training loop prepares the next batch's images in a background thread (``AccelerateConfig.prefetch``),
   so where the CPU keeps up, the step it pays is the total minus the preprocessing row.
2. **HF LoRA step**: the same base weights, peft ``LoraConfig`` on the same modules, the stock processor
   on the same windows (text + every image of every window) and a causal-LM forward (labels = the text
   tokens) + backward + the same optimizer step. The ratio row divides evta's times by these. One more step
   of each under torch's ``FlopCounterMode`` (``--no-flops``: skip) gives the FLOP-count ceiling: evta's
   step does the HF step's work on the same windows plus the no-grad target pass, so its throughput can
   reach at most flops_HF / flops_evta of the HF step's (near 3/4 where the language model dominates:
   forward + backward ≈ 3 forward passes, plus one); the report says what fraction of it was measured.
3. **scoring**: windows/s of ``score_windows`` over one episode of ``--score-frames`` frames (every frame an
   anchor; the per-frame cache).
4. **memory**: ``torch.cuda.max_memory_allocated`` over a TD step at each ``--memory-batches`` size, without
   and with gradient checkpointing ("OOM" where it does not fit; "n/a" on CPU).

Writes bench/out/gpu_check.json (``--out``).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import functools
import gc
import math
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from _common import BUSY_OK_HELP, OUT_DIR, require_idle
from evta.config import opt
from evta.results import Column, machine, parse_config, print_table, write_result

# Qwen/Qwen3-VL-4B-Instruct's config.json shapes (its weights are not needed: they are random here).
QWEN3_VL_4B_TEXT = dict(hidden_size=2560, intermediate_size=9728, num_hidden_layers=36, num_attention_heads=32,
                        num_key_value_heads=8, head_dim=128,
                        rope_parameters={"rope_type": "default", "rope_theta": 5000000.0,
                                         "mrope_section": [24, 20, 20], "mrope_interleaved": True})
QWEN3_VL_4B_VISION = dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16,
                          num_position_embeddings=2304, deepstack_visual_indexes=[5, 11, 17])
QWEN3_VL_4B_VOCAB = 151936  # embedding rows (tied with the LM head), though the tiny tokenizer uses ~520
QWEN3_VL_4B_MAX_POSITIONS = 262144

CAMERAS = ("third", "wrist")
TASK = "push the puck to the goal"
PARTS = ("preprocess", "target", "forward", "backward", "optimizer")
EVTA, REFERENCE, RATIO, SCORING, MEMORY = "evta TD step", "HF LoRA step", "evta / HF LoRA", "scoring", "memory"
SKIPPED = "skipped (--max-seconds)"


# ---------------------------------------------------------------------------------------------- timing
class PartTimer:
    """Seconds per named part; a part nested in another is taken out of the outer one's time."""

    def __init__(self, sync: Callable[[], None]):
        self.sync = sync
        self.totals: dict[str, float] = {}
        self._children: list[float] = []

    def reset(self) -> None:
        self.totals = {}

    @contextlib.contextmanager
    def part(self, name: str) -> Iterator[None]:
        self.sync()
        start = time.perf_counter()
        self._children.append(0.0)
        try:
            yield
        finally:
            self.sync()
            elapsed = time.perf_counter() - start
            inner = self._children.pop()
            self.totals[name] = self.totals.get(name, 0.0) + elapsed - inner
            if self._children:
                self._children[-1] += elapsed

    def wrap(self, obj: Any, method: str, name: str) -> None:
        """Time every call of ``obj.method`` as part ``name`` (an instance attribute shadows the method)."""
        fn = getattr(obj, method)

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.part(name):
                return fn(*args, **kwargs)

        setattr(obj, method, timed)


class Deadline:
    """``--max-seconds``: what is left of the budget, and whether an estimated piece of work still fits."""

    def __init__(self, seconds: float):
        self.end = time.monotonic() + seconds

    def left(self) -> float:
        return self.end - time.monotonic()

    def fits(self, estimate_s: float) -> bool:
        return self.left() > estimate_s


def summarize(steps: list[dict[str, float]], batch: int) -> dict[str, Any]:
    """Median of each part and of the step total over the measured steps."""
    parts = {f"{p}_s": statistics.median(s.get(p, 0.0) for s in steps) for p in PARTS}
    total = statistics.median(sum(s.values()) for s in steps)
    return {**parts, "total_s": total, "windows_per_s": batch / total, "steps": len(steps)}


def count_flops(step: Callable[[], None]) -> float | None:
    """FLOPs of one more ``step``, as torch's ``FlopCounterMode`` counts them (matmuls, convolutions and
    attention, forward and backward); None when it runs out of device memory."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    try:
        with counter:
            step()
    except torch.OutOfMemoryError:
        release_memory()
        return None
    return float(counter.get_total_flops())


def run_steps(step: Callable[[], None], timer: PartTimer, warmup: int, steps: int,
              deadline: Deadline) -> list[dict[str, float]] | None:
    """Each measured step's parts; ``None`` when a step ran out of device memory."""
    try:
        for _ in range(warmup):
            step()
        measured = []
        for _ in range(steps):
            timer.reset()
            step()
            measured.append(dict(timer.totals))
            if deadline.left() <= 0:
                break
        return measured
    except torch.OutOfMemoryError:
        return None  # the frames holding the step's tensors go with the exception


# ---------------------------------------------------------------------------------------------- device
def is_cuda(device: str) -> bool:
    return torch.device(device).type == "cuda"


def synchronizer(device: str) -> Callable[[], None]:
    return torch.cuda.synchronize if is_cuda(device) else (lambda: None)


def reset_peak(device: str) -> None:
    gc.collect()
    if is_cuda(device):
        torch.cuda.synchronize()
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def peak_memory_mb(device: str) -> float | str:
    return round(torch.cuda.max_memory_allocated() / 2**20, 1) if is_cuda(device) else "n/a"


# ---------------------------------------------------------------------------------------------- models
def base_config(tokenizer: Any, tiny: bool) -> Any:
    """A ``Qwen3VLConfig``: the tiny sizes, or Qwen3-VL-4B's (vocabulary rows and tied LM head included)."""
    from evta.models.tiny_qwen import build_config

    if tiny:
        return build_config(tokenizer)
    config = build_config(tokenizer, text=dict(QWEN3_VL_4B_TEXT), vision=dict(QWEN3_VL_4B_VISION))
    config.text_config.vocab_size = QWEN3_VL_4B_VOCAB
    config.text_config.max_position_embeddings = QWEN3_VL_4B_MAX_POSITIONS
    config.tie_word_embeddings = True
    return config


def build_base(config: Any, device: str, dtype: torch.dtype, seed: int) -> Any:
    """``Qwen3VLForConditionalGeneration`` with random weights, created on ``device`` (no CPU copy)."""
    from transformers import Qwen3VLForConditionalGeneration

    torch.manual_seed(seed)
    with torch.device(device):
        base = Qwen3VLForConditionalGeneration._from_config(copy.deepcopy(config), dtype=dtype,
                                                            attn_implementation="sdpa")
    return base.eval()


def build_reward_model(config: Any, processor: Any, args: argparse.Namespace) -> Any:
    from evta.models.qwen3vl import Qwen3VLRewardModel
    from evta.training.presets import PAPER_PRESET

    base = build_base(config, args.device, args.dtype, args.seed)
    model_cfg = PAPER_PRESET.model_config(base_model=f"random {args.shape}", cameras=CAMERAS,
                                          image_size=(args.image_size, args.image_size),
                                          dtype=str(args.dtype).removeprefix("torch."),
                                          prompt_style=args.prompt_style)
    torch.manual_seed(args.seed)
    return Qwen3VLRewardModel(model_cfg, base=base, processor=processor, device=args.device)


def release_memory() -> None:
    """Collect what the caller just deleted (models hold reference cycles) and give CUDA memory back."""
    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


# ---------------------------------------------------------------------------------------------- data
def make_episodes(args: argparse.Namespace, count: int) -> list[Any]:
    from evta.data.episode import Episode

    rng = np.random.default_rng(args.seed)
    size = args.image_size
    return [Episode(task=TASK, name=f"ep{i}", success=bool(i % 2), observations={
        k: rng.integers(0, 256, (args.episode_frames, size, size, 3), dtype=np.uint8) for k in CAMERAS})
        for i in range(count)]


def make_batch(source: Any, cfg: Any, batch: int, seed: int) -> Any:
    """``batch`` independent anchors (the paper preset's chunk = 1), drawn over every stored frame."""
    from evta.training.batching import Chunk, build_batch

    pairs = [(e, t) for e in range(len(source)) for t in range(source.meta[e][0])]
    picks = np.random.default_rng([seed, batch]).choice(len(pairs), size=batch, replace=False)
    chunks = [Chunk(pairs[j][0], (pairs[j][1],)) for j in sorted(picks)]
    return build_batch(source, chunks, cfg, list(CAMERAS), shared=True)  # as the loop builds them for the VLM


def reference_windows(model: Any, batch: Any) -> tuple[list[str], list[np.ndarray]]:
    """The online windows x_t of ``batch`` as the stock processor takes them: one text per window (evta's
    prompt, one image placeholder per image) and every image of every window, in prompt order."""
    texts, images = [], []
    for task, row in zip(batch.tasks, batch.local):
        valid = row[row >= 0]
        if model.config.prompt_style == "release":  # every frame; padded ones as black images
            texts.append(model.prompt_text(task, len(row)))
            images += [batch.frames[k][j].numpy() if j >= 0 else np.zeros_like(batch.frames[k][0].numpy())
                       for j in row for k in CAMERAS]
            continue
        texts.append(model.prompt_text(task, len(valid)))
        images += [batch.frames[k][j].numpy() for j in valid for k in CAMERAS]
    return texts, images


# ---------------------------------------------------------------------------------------------- steps
def evta_step(model: Any, target: Any, optimizer: torch.optim.Optimizer, batch: Any, cfg: Any,
              timer: PartTimer) -> Callable[[], None]:
    """One TD step as :func:`evta.training.train` takes it (target pass inside ``loss_and_stats``)."""
    from evta.training.objectives.loss import loss_and_stats

    params = [p for p in model.parameters() if p.requires_grad]

    def step() -> None:
        with timer.part("forward"):  # minus the target pass and preprocessing, timed inside it
            loss, _ = loss_and_stats(model, target, batch, cfg)
        with timer.part("backward"):
            loss.backward()
        with timer.part("optimizer"):
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)

    return step


def reference_step(peft_model: Any, processor: Any, optimizer: torch.optim.Optimizer, texts: list[str],
                   images: list[np.ndarray], args: argparse.Namespace, grad_clip: float,
                   timer: PartTimer) -> Callable[[], None]:
    """A plain LoRA fine-tune step: processor → causal-LM forward with labels → backward → AdamW."""
    pixels = args.image_size * args.image_size
    size = {"size": {"shortest_edge": pixels, "longest_edge": pixels}}
    params = [p for p in peft_model.parameters() if p.requires_grad]
    image_token = peft_model.base_model.model.config.image_token_id
    autocast = torch.autocast(torch.device(args.device).type, dtype=torch.bfloat16, enabled=args.precision == "bf16")

    def step() -> None:
        with timer.part("preprocess"):
            inputs = processor(text=texts, images=images, padding=True, padding_side="left", return_tensors="pt",
                               **size)
            labels = inputs["input_ids"].masked_fill((inputs["attention_mask"] == 0)
                                                     | (inputs["input_ids"] == image_token), -100)
        with timer.part("forward"):
            inputs = {k: v.to(args.device) for k, v in inputs.items()}
            inputs["pixel_values"] = inputs["pixel_values"].to(args.dtype)
            with autocast:
                loss = peft_model(**inputs, labels=labels.to(args.device), use_cache=False).loss
        with timer.part("backward"):
            loss.backward()
        with timer.part("optimizer"):
            if grad_clip:
                torch.nn.utils.clip_grad_norm_(params, grad_clip)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)

    return step


def adamw(model: Any, cfg: Any) -> torch.optim.Optimizer:
    return torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.lr,
                             weight_decay=cfg.weight_decay)


# ---------------------------------------------------------------------------------------------- report
COLUMNS = [Column("row", "part"), Column("batch"), Column("gradient_checkpointing", "ckpt"),
           Column("preprocess_s", "preprocess s", ".3f"), Column("target_s", "target s", ".3f"),
           Column("forward_s", "forward s", ".3f"), Column("backward_s", "backward s", ".3f"),
           Column("optimizer_s", "optimizer s", ".3f"), Column("total_s", "total s", ".3f"),
           Column("windows_per_s", "windows/s", ".3f"), Column("peak_memory_mb", "peak MiB", ".1f"),
           Column("estimate_mb", "estimate MiB", ".1f"), Column("flops", "GFLOP", ".3f"),
           Column("status")]


def table_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The timing rows, the ratio row, the scoring row and the memory rows, in the table's order."""
    return [*result["timing"], result["ratio"], result["scoring"], *result["memory"]]


def show(row: dict[str, Any]) -> dict[str, Any]:
    """A row as printed: FLOPs in GFLOP (the ratio row's is a ratio), checkpointing on/off."""
    shown = dict(row)
    if row.get("flops") is not None and row["row"] != RATIO:
        shown["flops"] = row["flops"] / 1e9
    if row.get("gradient_checkpointing") is not None:
        shown["gradient_checkpointing"] = "on" if row["gradient_checkpointing"] else "off"
    return shown


def print_summary(result: dict[str, Any]) -> None:
    print_table([show(r) for r in table_rows(result)], COLUMNS,
                title=f"gpu_check: {result['shape']} on {result['device_name']} ({result['dtype']}, prompt style "
                      f"{result['prompt_style']}), {result['parameters'] / 1e6:.1f}M parameters "
                      f"({result['trainable_parameters'] / 1e6:.2f}M trainable), images "
                      f"{result['image_size']}x{result['image_size']}, {result['tokens_per_image']} visual tokens each")
    print("(ratio row: evta's time / the HF LoRA step's time per part; the HF step has no target pass)")
    if "flop_ratio" in result:
        print(f"FLOP-count ceiling: evta's step counts {result['flop_ratio']:.2f}x the HF step's FLOPs, so its "
              f"throughput can reach at most {result['throughput_ceiling']:.2f}x the HF step's; measured "
              f"{result['throughput_vs_hf']:.2f}x = {result['efficiency_vs_ceiling']:.2f} of that ceiling")


# ---------------------------------------------------------------------------------------------- main
@dataclasses.dataclass
class GpuCheckConfig:
    """The options of ``gpu_check.py``."""

    device: str | None = opt(None, "cuda, cuda:N or cpu (default: cuda when available)")
    tiny: bool = opt(False, "the tiny Qwen3-VL config instead of the 4B shapes (the default on CPU)")
    image_size: int | None = opt(None, "square image side, a multiple of 32 (default: 256 as in the paper preset; 64 tiny)")
    batch: int = opt(8, "windows per step in the timed steps")
    warmup: int = opt(1, "untimed steps before each timing")
    steps: int = opt(3, "timed steps (the median is reported)")
    memory_batches: list[int] = opt([8, 32], "batch sizes whose peak memory is measured, with and without checkpointing", nargs="+")
    memory_steps: int = opt(2, "steps per memory measurement")
    score_frames: int = opt(64, "frames (= windows) of the scored episode")
    episode_frames: int = opt(41, "frames per synthetic training episode")
    threads: int = opt(0, "torch CPU threads (0: torch's default)")
    seed: int = opt(0, "seed of the random weights and images")
    max_seconds: float = opt(200.0, "stop before this many seconds from the start: what would not fit is skipped and "
                             "reported as such")
    flops: bool = opt(True, "count each step's FLOPs (one more step under torch's FlopCounterMode) for the "
                             "FLOP-count ceiling of the evta / HF ratio")
    prompt_style: str = opt("evta", "the model's input format: evta's, or the authors' release's (black padding frames, "
                             "images at their own size)", choices=["evta", "release"])
    out: str = opt(str(OUT_DIR / "gpu_check.json"), "where the JSON goes")
    busy_ok: bool = opt(False, BUSY_OK_HELP)


def parse_args(argv: Sequence[str] | None) -> GpuCheckConfig:
    args = parse_config(GpuCheckConfig, __doc__, argv, full_doc=True)
    cuda = torch.cuda.is_available()
    args.device = args.device or ("cuda" if cuda else "cpu")
    if is_cuda(args.device) and not cuda:
        raise SystemExit(f"gpu_check: --device {args.device}: no CUDA device is available")
    args.tiny = args.tiny or not is_cuda(args.device)
    args.image_size = args.image_size or (64 if args.tiny else 256)
    if args.image_size % 32:
        raise SystemExit(f"gpu_check: --image-size {args.image_size}: must be a multiple of 32 (patch 16 x merge 2)")
    if min(args.batch, args.steps, args.memory_steps, args.score_frames, *args.memory_batches) < 1:
        raise SystemExit("gpu_check: --batch, --steps, --memory-steps, --score-frames and --memory-batches must be >= 1")
    args.shape = "tiny Qwen3-VL" if args.tiny else "Qwen3-VL-4B shapes"
    args.dtype = torch.bfloat16 if is_cuda(args.device) else torch.float32
    args.precision = "bf16" if is_cuda(args.device) else "fp32"
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    load = require_idle(args, "gpu_check")
    deadline = Deadline(args.max_seconds)
    started = time.monotonic()
    if args.threads:
        torch.set_num_threads(args.threads)

    from evta.models.qwen3vl import REWARD_TOKEN, require_vlm

    require_vlm()  # a clear "pip install 'evta[vlm]'" before the imports below fail
    import peft
    import transformers
    from peft import get_peft_model

    from evta.models.tiny_qwen import build_image_processor, build_tokenizer, image_only_processor
    from evta.training.presets import PAPER_PRESET
    from evta.training.source import EpisodeSource

    sync = synchronizer(args.device)
    timer = PartTimer(sync)
    tokenizer = build_tokenizer()
    tokenizer.add_special_tokens({"additional_special_tokens": [REWARD_TOKEN]})  # as the reward model does
    processor = image_only_processor(build_image_processor(args.image_size), tokenizer)
    config = base_config(tokenizer, args.tiny)
    batches = sorted({args.batch, *args.memory_batches})
    source = EpisodeSource(make_episodes(args, count=math.ceil(max(batches) / args.episode_frames) + 3))
    train_cfg = {b: PAPER_PRESET.train_config(batch_size=b, precision=args.precision) for b in batches}
    data = {b: make_batch(source, train_cfg[b], b, args.seed) for b in batches}

    start = time.monotonic()
    model = build_reward_model(config, processor, args)
    build_s = time.monotonic() - start
    lora_config = copy.deepcopy(model.lora_config)
    result: dict[str, Any] = {
        "benchmark": "gpu_check", "shape": args.shape, "device": args.device, "prompt_style": args.prompt_style,
        "device_name": torch.cuda.get_device_name(args.device) if is_cuda(args.device) else machine()["processor"],
        "dtype": str(args.dtype).removeprefix("torch."), "precision": args.precision,
        "parameters": sum(p.numel() for p in model.parameters()),
        "trainable_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "image_size": args.image_size, "tokens_per_image": model.tokens_per_image, "cameras": list(CAMERAS),
        "window": model.window, "stride": model.stride, "lora_rank": model.config.lora_rank,
        "warmup": args.warmup, "steps": args.steps, "memory_steps": args.memory_steps,
        "model_build_s": round(build_s, 2), "max_seconds": args.max_seconds, "load_at_start": load,
        "transformers": transformers.__version__, "peft": peft.__version__,
        "timing": [], "ratio": {"row": RATIO}, "scoring": {"row": SCORING, "status": SKIPPED}, "memory": [],
    }
    texts, images = reference_windows(model, data[args.batch])
    # tokens of the longest window once the processor expands each image placeholder
    result["sequence_length_max"] = max(len(tokenizer(t, add_special_tokens=False)["input_ids"])
                                        + t.count("<|image_pad|>") * (model.tokens_per_image - 1) for t in texts)
    per_window_s = 0.0  # the evta step's time per window, to guess what still fits

    # 1. evta's TD step
    cfg = train_cfg[args.batch]
    target = model.make_target()
    timer.wrap(model, "preprocess_images", "preprocess")
    timer.wrap(target, "encode_frames", "target")
    timer.wrap(target, "score_features", "target")
    optimizer = adamw(model, cfg)
    row: dict[str, Any] = {"row": EVTA, "batch": args.batch, "gradient_checkpointing": False}
    if deadline.fits(0.0):
        model.train()
        reset_peak(args.device)
        step = evta_step(model, target, optimizer, data[args.batch], cfg, timer)
        steps = run_steps(step, timer, args.warmup, args.steps, deadline)
        if steps is None:
            row.update(status="OOM", peak_memory_mb="OOM")
        else:
            row.update(summarize(steps, args.batch), peak_memory_mb=peak_memory_mb(args.device))
            per_window_s = row["total_s"] / args.batch
            if args.flops and deadline.fits(row["total_s"] * 3):
                row["flops"] = count_flops(step)
    else:
        row["status"] = SKIPPED
    result["timing"].append(row)
    del target, optimizer, model
    release_memory()

    # 2. the plain Hugging Face LoRA fine-tune of the same weights, on the same windows
    row = {"row": REFERENCE, "batch": args.batch, "gradient_checkpointing": False}
    if deadline.fits(build_s + (args.warmup + args.steps) * per_window_s * args.batch):
        reference = get_peft_model(build_base(config, args.device, args.dtype, args.seed), lora_config)
        reference.train()
        optimizer = adamw(reference, cfg)
        reset_peak(args.device)
        step = reference_step(reference, processor, optimizer, texts, images, args, cfg.grad_clip, timer)
        steps = run_steps(step, timer, args.warmup, args.steps, deadline)
        if steps is None:
            row.update(status="OOM", peak_memory_mb="OOM")
        else:
            row.update(summarize(steps, args.batch), peak_memory_mb=peak_memory_mb(args.device))
            if args.flops and deadline.fits(row["total_s"] * 3):
                row["flops"] = count_flops(step)
        optimizer.zero_grad(set_to_none=True)
        del reference, optimizer
        release_memory()
    else:
        row["status"] = SKIPPED
    result["timing"].append(row)
    evta_row, ref_row = result["timing"]
    if "status" not in evta_row and "status" not in ref_row:
        result["ratio"].update({f"{p}_s": evta_row[f"{p}_s"] / ref_row[f"{p}_s"] for p in PARTS
                                if ref_row[f"{p}_s"] > 0})
        result["ratio"]["total_s"] = evta_row["total_s"] / ref_row["total_s"]
        result["ratio_total"] = result["ratio"]["total_s"]
        if evta_row.get("flops") and ref_row.get("flops"):
            # the FLOP-count ceiling: evta's step cannot take less than flops_evta / flops_HF of the HF step's
            # time at equal hardware efficiency (its extra work is the no-grad target pass); efficiency is that
            # ceiling over the measured time ratio (1: evta's step runs as efficiently as the HF step)
            flop_ratio = evta_row["flops"] / ref_row["flops"]
            result["ratio"]["flops"] = flop_ratio
            result.update(flop_ratio=flop_ratio, throughput_ceiling=1.0 / flop_ratio,
                          throughput_vs_hf=ref_row["total_s"] / evta_row["total_s"],
                          efficiency_vs_ceiling=flop_ratio / result["ratio_total"])
    else:
        result["ratio"]["status"] = evta_row.get("status") or ref_row["status"]

    # 3. scoring throughput and 4. peak memory, on a fresh reward model
    if deadline.fits(build_s + args.score_frames * per_window_s):
        model = build_reward_model(config, processor, args)
        score_row(model, args, result, sync, deadline)
        memory_rows(model, args, train_cfg, data, result, timer, deadline, per_window_s)
        del model
        release_memory()
    else:
        result["memory"] = [{"row": MEMORY, "batch": b, "gradient_checkpointing": g, "status": SKIPPED}
                            for g in (False, True) for b in args.memory_batches]

    result["skipped"] = [r["row"] + (f" batch {r['batch']}" if "batch" in r else "")
                         for r in [*result["timing"], result["ratio"], result["scoring"], *result["memory"]]
                         if r.get("status") == SKIPPED]
    result["elapsed_s"] = round(time.monotonic() - started, 1)
    print_summary(result)
    if result["skipped"]:
        print(f"skipped to stay within --max-seconds {args.max_seconds:g}: {', '.join(result['skipped'])}")
    summary = {k: v for k, v in result.items() if k not in ("timing", "ratio", "scoring", "memory", "load_at_start")}
    ratio = result["ratio"].get("total_s")
    ratio = f"{ratio:.2f}x" if isinstance(ratio, float) else result["ratio"].get("status", "not measured")
    write_result(args.out, "gpu_check", config=vars(args), rows=table_rows(result), columns=COLUMNS, summary=summary,
                 headline=f"evta / HF LoRA step time {ratio} on {result['device_name']}",
                 machine_info=machine(result["load_at_start"]))
    return 0


def score_row(model: Any, args: argparse.Namespace, result: dict[str, Any], sync: Callable[[], None],
              deadline: Deadline) -> None:
    """Windows/s of the scoring path over one episode, every frame an anchor (best of two passes)."""
    from evta.data.windows import window_indices

    rng = np.random.default_rng([args.seed, 1])
    obs = {k: rng.integers(0, 256, (args.score_frames, args.image_size, args.image_size, 3), dtype=np.uint8)
           for k in CAMERAS}
    idx = window_indices(np.arange(args.score_frames), model.window, model.stride)
    model.eval()
    with torch.no_grad():
        model.score_windows(TASK, obs, idx[:2])  # warm-up
        times = []
        for _ in range(2):
            sync()
            start = time.perf_counter()
            model.score_windows(TASK, obs, idx)
            sync()
            times.append(time.perf_counter() - start)
            if deadline.left() <= 0:
                break
    best = min(times)
    result["scoring"] = {"row": SCORING, "batch": model.config.score_batch_size, "total_s": best,
                         "windows_per_s": len(idx) / best, "windows": len(idx)}


def memory_rows(model: Any, args: argparse.Namespace, train_cfg: dict[int, Any], data: dict[int, Any],
                result: dict[str, Any], timer: PartTimer, deadline: Deadline, per_window_s: float) -> None:
    """Peak memory of a TD step per batch size, without and then with gradient checkpointing, beside the
    estimate (:mod:`evta.models.memory`) that the training loop plans micro-batches from."""
    from evta.models.memory import estimate_memory

    estimate = estimate_memory(model, dtype=args.dtype)
    target = model.make_target()
    optimizer = adamw(model, train_cfg[args.batch])
    model.train()
    for checkpointing in (False, True):
        if checkpointing:
            model.enable_gradient_checkpointing()
        for b in args.memory_batches:
            row: dict[str, Any] = {"row": MEMORY, "batch": b, "gradient_checkpointing": checkpointing,
                                   "estimate_mb": round(estimate.total(b, checkpointing) / 2**20, 1)}
            result["memory"].append(row)
            if not deadline.fits(args.memory_steps * b * per_window_s * (1.5 if checkpointing else 1.0)):
                row["status"] = SKIPPED
                continue
            reset_peak(args.device)
            steps = run_steps(evta_step(model, target, optimizer, data[b], train_cfg[b], timer), timer, 0,
                              args.memory_steps, deadline)
            optimizer.zero_grad(set_to_none=True)
            if steps is None:
                release_memory()
                row.update(status="OOM", peak_memory_mb="OOM")
                continue
            summary = summarize(steps, b)
            row.update(total_s=summary["total_s"], windows_per_s=summary["windows_per_s"], steps=summary["steps"],
                       peak_memory_mb=peak_memory_mb(args.device))
            if isinstance(row["peak_memory_mb"], float):
                row["estimate_over_measured"] = round(row["estimate_mb"] / row["peak_memory_mb"], 3)
    del target, optimizer
    release_memory()


if __name__ == "__main__":
    raise SystemExit(main())
