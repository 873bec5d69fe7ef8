"""Where a training step's encoder time goes, by operator, and what the layout and compiler levers give.

    .venv/bin/python bench/bench_encoder.py [--images 352] [--threads 1] [--compile]

The conv encoder (4 stride-2 3x3 convs with GroupNorm and SiLU, 64x64 RGB) is most of a training step:
a TD step of the main job encodes ~352 images with gradients (32 windows x ~5.5 frames x 2 cameras) and
~384 without (the target's x_t⁺). This times forward + backward over ``--images`` images as the model
runs it (micro-batches of ``ConvEncoder.micro_batch`` images; NHWC uint8 permuted, i.e. channels-last in
memory), as one call over all images, with a contiguous NCHW input, and, with
``--compile``, under ``torch.compile`` (the compile time is reported too), then profiles the
as-shipped path by operator. One thread by default: the main job trains two methods at once, one
thread each. Writes bench/out/bench_encoder.json.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import torch

from _common import BenchOptions, out_option, parse_timing_config
from evta.config import opt, same_as
from evta.models.reward_model import ConvEncoder
from evta.results import Column, machine, print_table, write_result


class _NCHW(torch.nn.Module):
    """The same encoder fed a contiguous NCHW float tensor (the usual PyTorch layout)."""

    def __init__(self, enc: ConvEncoder):
        super().__init__()
        self.enc = enc

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div(255.0).sub(0.5).contiguous()
        return self.enc.proj(self.enc.conv(x).flatten(1))


@dataclasses.dataclass
class EncoderConfig:
    """The options of ``bench_encoder.py``."""

    images: int = opt(352, "images per forward + backward pass")
    size: int = same_as(BenchOptions, "size")
    threads: int = same_as(BenchOptions, "threads", default=1)
    repeats: int = opt(8, "interleaved rounds over the variants")
    compile: bool = opt(False, "also time torch.compile (minutes to compile)")
    out: str = out_option("bench_encoder")


def main() -> None:
    args, load = parse_timing_config(EncoderConfig, __doc__, "bench_encoder")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    enc = ConvEncoder((32, 64, 64, 128), 128)
    images = torch.randint(0, 255, (args.images, args.size, args.size, 3), dtype=torch.uint8)

    def fwd_bwd(module, micro_batch):
        def run():
            enc.micro_batch = micro_batch
            enc.zero_grad(set_to_none=True)
            module(images).sum().backward()
        return run

    def fwd(module, micro_batch):
        def run():
            enc.micro_batch = micro_batch
            with torch.no_grad():
                module(images)
        return run

    shipped = enc.micro_batch
    variants = {f"as shipped (micro-batches of {shipped})": (enc, shipped), "one call over all images": (enc, 0),
                "one call, contiguous NCHW": (_NCHW(enc), 0)}
    if args.compile:
        start = time.perf_counter()
        compiled = torch.compile(enc, dynamic=True)
        fwd_bwd(compiled, shipped)()
        compile_s = time.perf_counter() - start
        variants["torch.compile"] = (compiled, shipped)
    timed: dict[str, dict[str, list[float]]] = {name: {"fwd_bwd": [], "fwd": []} for name in variants}
    for module, mb in variants.values():  # warm-up
        fwd_bwd(module, mb)()
        fwd(module, mb)()
    for _ in range(args.repeats):  # interleaved, so drift in the machine's speed hits every variant alike
        for name, (module, mb) in variants.items():
            for part, make in (("fwd_bwd", fwd_bwd), ("fwd", fwd)):
                start = time.perf_counter()
                make(module, mb)()
                timed[name][part].append(time.perf_counter() - start)
    enc.micro_batch = shipped
    rows = []
    for name, parts in timed.items():
        row = {"variant": name, "fwd_bwd_s": min(parts["fwd_bwd"]), "fwd_bwd_median_s": statistics.median(parts["fwd_bwd"]),
               "fwd_s": min(parts["fwd"]), "fwd_median_s": statistics.median(parts["fwd"])}
        if name == "torch.compile":
            row["compile_s"] = round(compile_s, 1)
        rows.append({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()})

    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(3):
            enc(images).sum().backward()
    ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in ops)
    by_op = [{"op": e.key, "share": round(e.self_cpu_time_total / total, 3)} for e in ops[:8]]

    print(f"\nencoder forward+backward over {args.images} {args.size}x{args.size} images, {args.threads} thread(s)")
    columns = [Column("variant"), Column("fwd_bwd_s", "fwd+bwd s", ".3f"), Column("fwd_bwd_median_s", "(median)", ".3f"),
               Column("fwd_s", "fwd s", ".3f"), Column("fwd_median_s", "(median)", ".3f"),
               Column("compile_s", "compile s")]
    print_table(rows, columns)
    print("time by operator (as shipped, forward+backward): "
          + ", ".join(f"{o['op']} {100 * o['share']:.0f}%" for o in by_op))
    write_result(args.out, "bench_encoder", config=vars(args), rows=rows, columns=columns,
                 summary={"time_by_operator": by_op},
                 headline=f"fwd+bwd {rows[0]['fwd_bwd_s']} s / {args.images} images",
                 machine_info=machine(load, args.threads))

if __name__ == "__main__":
    main()
