"""Achieved FLOP/s of a training step against the measured matrix-multiply peak of this machine.

    .venv/bin/python bench/bench_flops.py [--threads 2] [--steps 6] [--matmul 1024]

FLOPs of one step (online forward + backward, the TD target pass, AdamW excluded as it is not counted
by the counter) are counted with ``torch.utils.flop_counter.FlopCounterMode``, per operator family, and
divided by the best-of-N step time. The peak is the best rate of an fp32 ``n x n @ n x n`` matmul with
the same thread count. Small convolutions (3x3, 32-128 channels, 64x64 → 4x4 maps), GroupNorm/SiLU
(memory-bound, uncounted) and a short transformer sequence (17 tokens, d=128) cannot reach matmul peak;
the table shows how far below it the step runs and where its FLOPs are. Writes bench/out/bench_flops.json.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict

import torch
from torch.utils.flop_counter import FlopCounterMode

from _common import BenchOptions, out_option, parse_timing_config
from bench_training import Trainer, counting_mode, make_episodes
from evta.config import opt, same_as
from evta.results import Column, machine, print_table, write_result


def matmul_peak(n: int, repeats: int) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best


@dataclasses.dataclass
class FlopsConfig:
    """The options of ``bench_flops.py``."""

    threads: int = same_as(BenchOptions, "threads")
    steps: int = same_as(BenchOptions, "steps", default=6)
    matmul: int = opt(1024, "side n of the n x n fp32 matmul that measures the peak")
    frame_skip: int = same_as(BenchOptions, "frame_skip")
    out: str = out_option("bench_flops")


def main() -> None:
    args, load_at_start = parse_timing_config(FlopsConfig, __doc__, "bench_flops")
    torch.set_num_threads(args.threads)

    peak = matmul_peak(args.matmul, 10)
    episodes = make_episodes(6, 61, 64, args.frame_skip)
    rows = []
    for method in ("td", "mc"):
        trainer = Trainer(episodes, method, 8, 32)
        trainer.step()
        with counting_mode(trainer.target), FlopCounterMode(display=False) as counter:
            windows = trainer.step()
        by_op: dict[str, float] = defaultdict(float)
        for _module, ops in counter.get_flop_counts().items():
            if _module != "Global":
                continue
            for op, flops in ops.items():
                by_op[str(op).split(".")[1] if "." in str(op) else str(op)] += flops
        total = counter.get_total_flops()
        best = float("inf")
        for _ in range(args.steps):
            start = time.perf_counter()
            trainer.step()
            best = min(best, time.perf_counter() - start)
        achieved = total / best
        rows.append({"method": method, "windows": windows, "gflop_per_step": round(total / 1e9, 3),
                     "step_s": round(best, 3), "achieved_gflops": round(achieved / 1e9, 2),
                     "fraction_of_peak": round(achieved / peak, 3),
                     "gflop_by_op": {k: round(v / 1e9, 3) for k, v in sorted(by_op.items(), key=lambda kv: -kv[1])}})

    print(f"\nmatmul peak ({args.matmul}^3 fp32, {args.threads} threads): {peak / 1e9:.1f} GFLOP/s")
    columns = [Column("method"), Column("windows"), Column("gflop_per_step", "GFLOP/step", ".3f"),
               Column("step_s", "step s", ".3f"), Column("achieved_gflops", "GFLOP/s", ".2f"),
               Column("fraction_of_peak", "of peak", ".3f")]
    print_table(rows, columns)
    for r in rows:
        print(f"{r['method']} FLOPs by operator: " + ", ".join(f"{k} {v:.2f}" for k, v in list(r["gflop_by_op"].items())[:4]))
    peak_gflops = round(peak / 1e9, 2)
    write_result(args.out, "bench_flops", config=vars(args), rows=rows, columns=columns,
                 summary={"matmul_peak_gflops": peak_gflops, **{r["method"]: r["fraction_of_peak"] for r in rows}},
                 headline=", ".join(f"{r['method']} {r['achieved_gflops']} GFLOP/s ({100 * r['fraction_of_peak']:.0f}% "
                                    f"of {peak_gflops})" for r in rows),
                 machine_info=machine(load_at_start, args.threads))

if __name__ == "__main__":
    main()
