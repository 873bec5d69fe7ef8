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

import argparse
import json
import os
import platform
import time
from collections import defaultdict
from pathlib import Path

try:
    from _common import parse_timing_args
except ImportError:  # imported as bench.bench_flops
    from bench._common import parse_timing_args

import torch
from torch.utils.flop_counter import FlopCounterMode

try:
    from bench_training import Trainer, counting_mode, make_episodes
except ImportError:  # run from the repository root
    from bench.bench_training import Trainer, counting_mode, make_episodes


def matmul_peak(n: int, repeats: int) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--matmul", type=int, default=1024)
    parser.add_argument("--frame-skip", type=int, default=2)
    parser.add_argument("--out", default=str(Path(__file__).parent / "out" / "bench_flops.json"))
    args, load_at_start = parse_timing_args(parser, "bench_flops")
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
    print(f"{'method':>6s} {'GFLOP/step':>11s} {'step s':>7s} {'GFLOP/s':>8s} {'of peak':>8s}  FLOPs by operator")
    for r in rows:
        ops = ", ".join(f"{k} {v:.2f}" for k, v in list(r["gflop_by_op"].items())[:4])
        print(f"{r['method']:>6s} {r['gflop_per_step']:>11.3f} {r['step_s']:>7.3f} {r['achieved_gflops']:>8.2f} "
              f"{100 * r['fraction_of_peak']:>7.1f}%  {ops}")
    result = {"benchmark": "bench_flops", "matmul_peak_gflops": round(peak / 1e9, 2), "matmul_n": args.matmul,
              "rows": rows, "summary": {r["method"]: r["fraction_of_peak"] for r in rows},
              "threads": args.threads, "cpu_count": os.cpu_count(), "load_avg_at_end": list(os.getloadavg()),
              "python": platform.python_version(), "torch": torch.__version__, "load_at_start": load_at_start}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
