"""Throughput of the Qwen3-VL reward model on a randomly initialised config: samples/s and peak memory.

    python bench/bench_vlm.py --size tiny                 # CPU, seconds
    python bench/bench_vlm.py --size 4b --device cuda     # Qwen3-VL-4B shapes, random weights, bf16

Measures, per window (w=5, two cameras, images at --image-size): a TD training step (online forward +
backward + AdamW step, target pass on x_t⁺ with w+1 frames, vision tower once per frame of the batch)
and scoring (per-frame cache). Prints a table and writes bench/out/bench_vlm.json.
The "4b" config follows the published Qwen3-VL-4B-Instruct config.json shapes as remembered here;
its weights are random, so only speed and memory mean anything.
"""

from __future__ import annotations

import dataclasses
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import BenchOptions, out_option
from evta.config import opt, same_as
from evta.results import Column, machine, parse_config, print_table, write_result  # noqa: E402

SIZES = {
    "tiny": ({}, {}),
    "small": (dict(hidden_size=256, intermediate_size=768, num_hidden_layers=4, num_attention_heads=4,
                   num_key_value_heads=2, head_dim=64),
              dict(depth=4, hidden_size=128, intermediate_size=512, num_heads=4, deepstack_visual_indexes=[1, 2])),
    "4b": (dict(hidden_size=2560, intermediate_size=9728, num_hidden_layers=36, num_attention_heads=32,
                num_key_value_heads=8, head_dim=128,
                rope_parameters={"rope_type": "default", "rope_theta": 5000000.0, "mrope_section": [24, 20, 20],
                                 "mrope_interleaved": True}),
           dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, num_position_embeddings=2304,
                deepstack_visual_indexes=[5, 11, 17])),
}


def peak_memory_mb(device: str) -> float:
    if device.startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB -> MiB (process peak RSS)


@dataclasses.dataclass
class VlmConfig:
    """The options of ``bench_vlm.py``."""

    size: str = opt("tiny", "image height and width, in pixels", choices=sorted(SIZES))
    device: str = opt("cpu", "torch device (cpu, cuda, cuda:N)")
    batch: int = opt(8, "windows per training step")
    image_size: int = same_as(BenchOptions, "size")
    steps: int = same_as(BenchOptions, "steps", default=5)
    threads: int = same_as(BenchOptions, "threads")
    gradient_checkpointing: bool = opt(False, "recompute activations in the backward pass")
    out: str = out_option("bench_vlm")


def main() -> int:
    args = parse_config(VlmConfig, __doc__)
    torch.set_num_threads(args.threads)

    from evta.data.windows import compact, next_window_indices, window_indices
    from evta.models.qwen3vl import Qwen3VLRewardConfig, Qwen3VLRewardModel
    from evta.models.tiny_qwen import build_tiny_qwen3vl

    text, vision = SIZES[args.size]
    dtype = "bfloat16" if args.device.startswith("cuda") else "float32"
    with tempfile.TemporaryDirectory() as tmp:
        base = build_tiny_qwen3vl(Path(tmp) / "base", image_size=args.image_size, text=dict(text),
                                  vision=dict(vision))
        cfg = Qwen3VLRewardConfig(base_model=str(base), local_files_only=True, cameras=("third", "wrist"),
                                  image_size=(args.image_size, args.image_size), dtype=dtype,
                                  gradient_checkpointing=args.gradient_checkpointing)
        model = Qwen3VLRewardModel(cfg, device=args.device)
    params = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    target = model.make_target()
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    rng = np.random.default_rng(0)
    frames_total = 40
    obs = {k: rng.integers(0, 256, (frames_total, args.image_size, args.image_size, 3), dtype=np.uint8)
           for k in cfg.cameras}
    anchors = rng.choice(np.arange(frames_total), size=args.batch, replace=False)
    tasks = ["push the puck to the goal"] * args.batch

    def train_step() -> None:
        frames, local = compact(window_indices(anchors, 5, 2))
        nframes, nlocal = compact(next_window_indices(anchors, frames_total - 1, 5, 2))
        with torch.no_grad():
            w, m = target.windows_from_features(target.encode_frames(model.frames_to_tensors(obs, nframes)), nlocal)
            y = target.score_features(tasks, w, m)
        w, m = model.windows_from_features(model.encode_frames(model.frames_to_tensors(obs, frames)), local)
        with torch.autocast(device_type=args.device.split(":")[0], dtype=torch.bfloat16,
                            enabled=args.device.startswith("cuda")):
            loss = torch.mean((model.score_features(tasks, w, m) - y) ** 2)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def sync() -> None:
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    model.train()
    train_step()  # warm-up
    sync()
    start = time.perf_counter()
    for _ in range(args.steps):
        train_step()
    sync()
    train_time = (time.perf_counter() - start) / args.steps
    train_peak = peak_memory_mb(args.device)

    model.eval()
    idx = window_indices(np.arange(frames_total), 5, 2)
    with torch.no_grad():
        model.score_windows("push the puck to the goal", obs, idx[:4])  # warm-up
        sync()
        start = time.perf_counter()
        model.score_windows("push the puck to the goal", obs, idx)
        sync()
    score_time = time.perf_counter() - start

    result = {
        "size": args.size, "device": args.device,
        "device_name": torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor()
        or platform.machine(), "threads": args.threads, "dtype": dtype, "parameters": params,
        "trainable_parameters": trainable, "image_size": args.image_size, "tokens_per_image": model.tokens_per_image,
        "batch": args.batch, "train_step_s": train_time, "train_windows_per_s": args.batch / train_time,
        "score_windows_per_s": frames_total / score_time, "peak_memory_mb": train_peak,
        "peak_memory_kind": "cuda max_memory_allocated" if args.device.startswith("cuda") else "process peak RSS",
        "gradient_checkpointing": args.gradient_checkpointing,
    }
    shown = ("size", "device", "device_name", "parameters", "trainable_parameters", "tokens_per_image", "batch",
             "train_step_s", "train_windows_per_s", "score_windows_per_s", "peak_memory_mb")
    print_table([{"metric": key, "value": f"{result[key]:.3f}" if isinstance(result[key], float) else result[key]}
                 for key in shown], [Column("metric"), Column("value")])
    write_result(args.out, "bench_vlm", config=vars(args), rows=[result],
                 headline=f"{result['train_windows_per_s']:.2f} training windows/s, {result['score_windows_per_s']:.1f} "
                          f"scored windows/s, peak {result['peak_memory_mb']:.0f} MB ({args.size}, {args.device})",
                 machine_info=machine(threads=args.threads))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
