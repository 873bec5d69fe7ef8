"""One TD training step vs one MC step on the same batch (goal: TD / MC <= 1.3).

    .venv/bin/python bench/bench_td_vs_mc.py [--steps 8] [--repeats 3] [--threads 2] [--frame-skip 2] [--obs-set cameras]

A batch of 32 windows (4 chunks of 8 anchors; the episodes of ``bench_training``: two 64x64 cameras, a 39-d
state and ``proprio``, read as ``--obs-set`` says, default ``cameras+proprio``; w=5, s=2) is built once
with ``training.build_batch`` for TD (it carries the ``x_t⁺`` frames too); MC uses the same batch. A step
is ``loss_and_stats`` + backward + AdamW step, as in ``train``. TD's extra cost is the target pass:
``p̂_θ⁻(x_t⁺)`` under no_grad, over the ``x_t⁺`` frames (one more per chunk than ``x_t``).

Rows:

* ``mc``: online forward + backward;
* ``td``: as ``train`` runs it (``make_target()``'s copy; in eval mode since commit e29fa53);
* ``td, target.eval()``: the target explicitly in eval mode, where torch uses its fused inference kernel
  for the transformer layers (identical math here: dropout is 0; the same as ``td`` once e29fa53 is in);
* ``td, target bf16``: the target pass under ``torch.autocast("cpu", torch.bfloat16)`` (a proposal, not
  what ``train`` does: this CPU has AMX-bf16; p̂ moves by ~2e-3);
* ``target pass`` / ``online fwd+bwd``: the two parts of a TD step timed alone.

FLOPs of each part are counted (``FlopCounterMode``), so the ratio can be read free of timing noise too.
Times are best of N interleaved steps on a shared machine. Writes bench/out/bench_td_vs_mc.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from evta.observations import DEFAULT_OBS_SET, OBS_SETS
from evta.training import (
    EpisodeSource,
    TrainConfig,
    build_batch,
    build_model,
    epoch_chunks,
    forward_windows,
    loss_and_stats,
    regression_targets,
)

try:
    from bench_training import counting_mode, make_episodes
except ImportError:  # run from the repository root
    from bench.bench_training import counting_mode, make_episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=8, help="timed steps per variant per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frame-skip", type=int, default=2)
    parser.add_argument("--chunk", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--obs-set", default=DEFAULT_OBS_SET, choices=OBS_SETS, help="what the model reads")
    parser.add_argument("--out", default=str(Path(__file__).parent / "out" / "bench_td_vs_mc.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    episodes = make_episodes(6, 61, 64, args.frame_skip)
    td_cfg = TrainConfig(method="td", chunk=args.chunk, batch_size=args.batch_size, text_encoder="hash",
                         progress_bar=False, obs_set=args.obs_set)
    mc_cfg = dataclasses.replace(td_cfg, method="mc")
    source = EpisodeSource(episodes)
    ids = list(range(len(episodes)))
    model = build_model(source, ids, td_cfg).train()
    target = model.make_target()
    target_eval = model.make_target().eval()
    optimizer = torch.optim.AdamW(model.parameters(), lr=td_cfg.lr)
    chunks = epoch_chunks(source, ids, args.chunk, 0, 0, td_cfg.stride)[: max(1, args.batch_size // args.chunk)]
    batch = build_batch(source, chunks, td_cfg, model.observation_keys)

    def step(cfg, tgt):
        loss, _ = loss_and_stats(model, tgt, batch, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def step_bf16_target():
        """TD with only the target pass under bf16 autocast (oneDNN/AMX kernels where the CPU has them)."""
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = regression_targets(batch, td_cfg, target_eval).float()
        p = forward_windows(model, batch.tasks, batch.frames, batch.local)
        loss = torch.mean((p - y) ** 2)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def target_pass():
        regression_targets(batch, td_cfg, target)

    def online_pass():
        p = forward_windows(model, batch.tasks, batch.frames, batch.local)
        optimizer.zero_grad(set_to_none=True)
        p.sum().backward()

    variants = {"mc": lambda: step(mc_cfg, None), "td": lambda: step(td_cfg, target),
                "td, target.eval()": lambda: step(td_cfg, target_eval), "td, target bf16": step_bf16_target,
                "target pass": target_pass, "online fwd+bwd": online_pass}
    for fn in variants.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, fn in variants.items():  # interleaved
            for _ in range(args.steps):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)

    from torch.utils.flop_counter import FlopCounterMode

    def flops(fn) -> float:
        with counting_mode(target), counting_mode(target_eval), FlopCounterMode(display=False) as counter:
            fn()
        return counter.get_total_flops()

    counted = {name: flops(fn) for name, fn in variants.items() if name not in ("td, target.eval()", "td, target bf16")}
    best = {k: min(v) for k, v in times.items()}
    med = {k: statistics.median(v) for k, v in times.items()}
    rows = [{"variant": k, "ms_best": round(1000 * best[k], 1), "ms_median": round(1000 * med[k], 1),
             "vs_mc": round(best[k] / best["mc"], 2), "gflop": round(counted[k] / 1e9, 3) if k in counted else None}
            for k in variants]
    online_frames = len(next(iter(batch.frames.values())))
    target_frames = len(next(iter(batch.next_frames.values())))
    print(f"\none step on {len(batch.tasks)} windows (chunk {args.chunk}, frame_skip {args.frame_skip}); "
          f"x_t frames {online_frames}, x_t+ frames {target_frames}; obs set {args.obs_set}; {args.threads} threads")
    print(f"{'variant':>18s} {'ms (best)':>10s} {'ms (median)':>12s} {'vs mc':>7s} {'GFLOP':>7s}")
    for r in rows:
        gflop = f"{r['gflop']:.3f}" if r["gflop"] is not None else "same"
        print(f"{r['variant']:>18s} {r['ms_best']:>10.1f} {r['ms_median']:>12.1f} {r['vs_mc']:>6.2f}x {gflop:>7s}")
    ratio = best["td"] / best["mc"]
    summary = {"td_over_mc": round(ratio, 2), "td_over_mc_median": round(med["td"] / med["mc"], 2),
               "td_target_eval_over_mc": round(best["td, target.eval()"] / best["mc"], 2),
               "td_target_bf16_over_mc": round(best["td, target bf16"] / best["mc"], 2),
               "flop_td_over_mc": round(counted["td"] / counted["mc"], 3),
               "target_pass_share_of_td": round(best["target pass"] / best["td"], 2)}
    result = {"benchmark": "bench_td_vs_mc", "rows": rows, "summary": summary, "goal": "td / mc <= 1.3",
              "goal_met": ratio <= 1.3, "x_t_frames": online_frames, "x_t_plus_frames": target_frames,
              "obs_set": args.obs_set, "threads": args.threads, "cpu_count": os.cpu_count(),
              "load_avg_at_end": list(os.getloadavg()),
              "python": platform.python_version(), "torch": torch.__version__,
              "note": "shared 2-core machine; other jobs were running, numbers are noisy"}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"TD/MC {summary['td_over_mc']}x (FLOPs {summary['flop_td_over_mc']}x); goal {result['goal']}: "
          f"{'met' if result['goal_met'] else 'NOT met'}; wrote {args.out}")


if __name__ == "__main__":
    main()
